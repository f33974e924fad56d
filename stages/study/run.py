"""The study stage: its own small pipeline (simulate -> extract -> refine -> sequences -> register), the four
trainings, then the measurement and the report (``reports/study/<preset>/mechanism.{md,json,png}``).

Every step calls the existing stage's ``run``; only two things are the study's own: the identity registration
store (:func:`write_identity_registration`, Δ = 0 everywhere, for the ablation) and the measurement
(:mod:`stages.study.measure`). Before the measurement every trained folder is checked (:func:`check_models`),
so that a missing model file stops the study with one clear paragraph before anything is written.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from data_schema.raw import RawStore
from data_schema.registration import RegistrationRootAttrs, RegistrationStore, write_shift_encoding
from data_schema.store import create_store, read
from models.trained import BEST, MODEL_JSON, read_meta
from stages.runtime import StageContext, map_ordered
from stages.study.config import ARMS, SPACING, STEPS, StudyConfig
from stages.study.errors import StudyError


@dataclass
class StudySummary:
    report: str
    results: dict[str, Any]
    seconds: float
    step_seconds: dict[str, float]
    warnings: list[str] = field(default_factory=list)


#: Files a finished training folder must hold for the study to measure it.
MODEL_FILES = (MODEL_JSON, BEST)


def run(config: StudyConfig, ctx: StageContext | None = None) -> StudySummary:
    ctx = ctx or StageContext.inline()
    progress = ctx.progress
    started = time.perf_counter()
    load_start = _load()
    steps = STEPS[STEPS.index(config.start_at) :]
    if "train" not in steps:
        check_models(config)  # fail before any work when the trainings to measure are not there
    seconds: dict[str, float] = {}
    notes: list[str] = []

    def timed(step: str, fn: Any, *args: Any) -> Any:
        t0 = time.perf_counter()
        progress.log(f"study {config.preset}: {step}")
        out = fn(*args)
        seconds[step] = round(time.perf_counter() - t0, 1)
        return out

    if "simulate" in steps:
        from stages import simulate

        timed("simulate", simulate.run, config.simulate_config(), ctx)
    if "extract" in steps:
        from stages import extract

        timed("extract", extract.run, config.extract_config(), ctx)
    if "refine" in steps:
        from stages import refine

        timed("refine", refine.run, config.refine_config(), ctx)
    if "sequences" in steps:
        from stages import sequences

        recordings = sorted(RawStore.open(config.path("raw")).names)
        if len(recordings) != config.splits.total:
            raise StudyError(
                f"{config.path('raw')} holds {len(recordings)} recording(s), but the study splits "
                f"{config.splits.total} "
                "(study.splits): re-run the study from the start (start_at: simulate)."
            )
        summary = timed("sequences", sequences.run, config.sequences_config(recordings), ctx)
        notes += summary.warnings
    if "register" in steps:
        from stages import register
        from stages.register import RegisterConfig

        reg = RegisterConfig(
            raw=config.path("raw"),
            poses=config.path("poses"),
            sequences=config.path("sequences"),
            out=config.path("registration"),
            sources=[config.odometry],
            spacings=[SPACING],
        )
        timed("register", register.run, reg, ctx)
        timed("identity", write_identity_registration, config)
    trained: dict[str, Any] = {}
    if "train" in steps:
        trained = timed("train", train_arms, config, ctx)
    metas = check_models(config)

    from stages.study.measure import measure
    from stages.study.report import write_report

    results = timed("evaluate", measure, config, metas, progress)
    results["train_seconds"] = {arm: round(float(m.get("seconds", float("nan"))), 1) for arm, m in metas.items()}
    results["trained_now"] = sorted(trained)
    results["step_seconds"] = seconds
    results["seconds"] = round(time.perf_counter() - started, 1)
    results["load"] = {"start_1min": load_start, "end_1min_5min_15min": _load(all_three=True), "cpus": os.cpu_count()}
    results["notes"] = notes
    write_report(config, results)
    return StudySummary(
        report=str(config.report_dir), results=results, seconds=results["seconds"], step_seconds=seconds, warnings=notes
    )


def _load(all_three: bool = False) -> Any:
    try:
        values = os.getloadavg()
    except OSError:  # not available on this platform
        return None
    return [round(v, 2) for v in values] if all_three else round(values[0], 2)


# -------------------------------------------------------------------------------------------- models


def check_models(config: StudyConfig) -> dict[str, dict[str, Any]]:
    """``{arm: model.json}`` of the four trained folders; a clear :class:`StudyError` for the first missing file."""
    metas = {}
    for arm, (model, _) in ARMS.items():
        folder = config.model_dir(arm)
        for name in MODEL_FILES:
            path = folder / name
            if not path.is_file():
                what = "the ablation (ST-Atte with Δ forced to the identity)" if arm == "st-atte-identity" else arm
                raise StudyError(
                    f"the study cannot measure {what}: its model file {path} is missing, so no table can be made and "
                    f"nothing was written. The study trains its four models (unet, t-atte, st-atte, st-atte-identity) "
                    f"under {config.data_dir / 'models'} in its train step: re-run `croptrail study --preset "
                    f"{config.preset} --start-at train` (or `dvc repro` / `dvc exp run` of the study stage), or "
                    "restore "
                    "the file if it was deleted by mistake."
                )
        meta = read_meta(folder)  # a TrainedModelError names the folder and what to do
        if meta.get("model") != model:
            raise StudyError(
                f"{folder} holds a {meta.get('model')!r} model, but the study's {arm} arm is a {model!r}: the folder "
                "was "
                f"written by something else. Re-run `croptrail study --preset {config.preset} --start-at train`."
            )
        metas[arm] = meta
    return metas


@dataclass(frozen=True)
class _TrainJob:
    arm: str
    config: Any  # TrainConfig (picklable)


def _train_one(job: _TrainJob) -> tuple[str, float]:
    from stages import train

    summary = train.run(job.config)
    return job.arm, summary.seconds


def train_arms(config: StudyConfig, ctx: StageContext) -> dict[str, float]:
    """Train the four arms on the executor, ``parallel_trainings`` at a time (the two ST networks first: they are the
    slowest and take the same time, so they overlap well; then T-Atte beside UNet)."""
    order = ["st-atte", "st-atte-identity", "t-atte", "unet"]
    jobs = [_TrainJob(arm, config.train_config(arm)) for arm in order]
    done: list[tuple[str, float]] = []
    n = config.parallel_trainings
    for k in range(0, len(jobs), n):  # at most parallel_trainings at once, whatever the executor's size
        chunk = jobs[k : k + n]
        done += map_ordered(
            ctx.executor,
            _train_one,
            chunk,
            progress=ctx.progress,
            description=f"study {config.preset}: train {', '.join(j.arm for j in chunk)}",
        )
    return dict(done)


# ------------------------------------------------------------------------------------ identity Δ


def write_identity_registration(config: StudyConfig) -> str:
    """``registration-identity.zarr``: the real store's layout and samples, with every shift 0 (valid).

    A zero shift sends every cell to itself, so the warp copies the state unchanged: the ST network then computes
    exactly what the T network does (the ablation). Target depth is 0 (unknown): with every shift 0 each cell
    receives exactly one source, so the z-buffer has nothing to decide.
    """
    real = RegistrationStore.open(config.path("registration"))
    provenance = {
        k: v for k, v in real.store.provenance.items() if k not in ("schema", "version", "software", "created")
    }
    provenance["identity"] = {
        "from": real.path,
        "note": "every shift forced to 0 (identity registration): the ablation",
    }
    out = config.path("identity")
    with create_store(
        out,
        "registration",
        provenance=provenance,
        root_attrs=RegistrationRootAttrs(real.recordings, identity=True),
    ) as writer:
        for name in real.names:
            group = real.view(name)
            attrs = replace(group.attrs, identity=True)
            g = writer.group(name, attrs=attrs)
            shape = tuple(group.shift.shape)
            shards = group.shift.shards
            shard = int(shards[0]) if shards else 8
            shift = writer.create_array(g, "shift", shape, shard_frames=shard, fill_value=0)
            write_shift_encoding(shift, group.scale)
            writer.create_array(g, "target_depth", shape[:-1], shard_frames=shard, fill_value=0)
            writer.write_array(g, "valid_fraction", np.ones(tuple(group.valid_fraction.shape), np.float32))
            writer.write_array(g, "recording", read(group.recording))
            writer.write_array(g, "frames", read(group.frames))
    return out


def report_paths(config: StudyConfig) -> dict[str, Path]:
    from stages.study.report import FILES

    return {k: config.report_dir / v for k, v in FILES.items()}
