"""The registration test: each trained ST model scored with Δ swapped at test time, beside the T and UNet models.

For every ST experiment and seed the eval split is scored with Δ from each pose source of the registration store,
with the controls (identity, shuffled, plane) and with Δ from noise-injected poses (:mod:`stages.robustness.noise`);
the baselines (T and UNet) are scored as trained. Registration error is the mean
end-point distance of a source's Δ from the ground truth's (pixels at the network input), where the store holds
ground truth. Every cell and difference gets the two-level (seeds x eval recordings) interval of the scoring core.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset

from data_schema.dataset import SequenceSource
from data_schema.errors import StoreError
from data_schema.poses import PosesStore
from data_schema.provenance import require_same_extract_run
from data_schema.raw import RawStore
from data_schema.registration import RegistrationStore, check_matches
from data_schema.sequences import SequencesStore
from models.trained import (
    MODEL_JSON,
    check_classes,
    is_registered,
    load_trained,
    network_dataset,
    read_meta,
    rgb_resize_of,
    seed_folder,
)
from models.trained.controls import CONTROLS, RegistrationControl, shift_error
from models.trained.inference import sample_confusions
from models.trained.provenance import trained_elsewhere
from models.trained.scoring import METRIC, Estimate, Evaluation, SeedBlockBootstrap, Unit
from stages.robustness.config import RobustnessConfig
from stages.robustness.errors import RobustnessError
from stages.robustness.noise import NoisyPoseRegistration
from stages.robustness.report import write_report
from stages.runtime import StageContext, check_store_preset

#: Ground-truth poses: the reference of the registration error (a real store has none; the error is then unknown).
REFERENCE = "gt"


@dataclass
class Variant:
    """One test-time Δ of one ST experiment: a pose source, or a control of the Δ it was trained with."""

    experiment: str
    delta: str  # the pose source, a control ("identity", "shuffled", "plane") or "noise <cm> cm <deg> deg"
    trained_with: str
    unit: Unit
    error_px: float  # mean end-point distance from the ground truth's Δ (nan: no ground truth)
    lost_share: float  # share of ground-truth-valid pixels this Δ leaves invalid
    estimate: Estimate | None = None
    versus_trained: Estimate | None = None  # this Δ - the Δ it was trained with
    versus_temporal: Estimate | None = None  # ST with this Δ - the T model of its family


@dataclass
class RobustnessSummary:
    out: str
    metric: str
    variants: list[Variant]
    baselines: dict[str, tuple[Unit, Estimate]]
    undecidable: str
    seconds: float
    warnings: list[str] = field(default_factory=list)


def run(config: RobustnessConfig, ctx: StageContext | None = None) -> RobustnessSummary:
    ctx = ctx or StageContext.inline()
    started = time.perf_counter()
    notes: list[str] = []
    metric = METRIC[config.preset]
    device = torch.device(
        "cuda" if config.device == "cuda" or (config.device == "auto" and ctx.device == "cuda") else "cpu"
    )
    if config.threads:
        torch.set_num_threads(config.threads)
    if config.registration_path is None:
        raise RobustnessError(
            f"{config.raw_path} / {config.sequences_path} were named without their registration: pass --registration "
            "(the output of `croptrail register` for these stores)."
        )
    raw = RawStore.open(config.raw_path)
    check_store_preset(config.preset, raw, "the registration test")
    sequences = SequencesStore.open(config.sequences_path)
    registration = RegistrationStore.open(config.registration_path)
    require_same_extract_run(raw.store, sequences.store, registration.store)
    if config.split not in sequences.splits:
        raise RobustnessError(f"{sequences.path} has no split {config.split!r}; it has {', '.join(sequences.splits)}.")
    sources = _sources(config, registration, sequences)
    folders = _folders(config, raw, sequences)
    targets = sequences.targets(config.spacing, config.split)

    noise_base = _noise_base(config, notes)
    evaluations: dict[str, list[Evaluation]] = {}
    errors: dict[str, tuple[float, float]] = {}
    references: dict[tuple[Any, ...], list[torch.Tensor]] = {}  # the ground truth's Δ per network input, read once
    variants_of: list[tuple[str, str, str]] = []  # (experiment, delta, trained_with)
    task = ctx.progress.task("registration test", total=len(folders))
    try:
        for (name, seed), (path, meta) in folders.items():
            network, meta = load_trained(path, device)
            if is_registered(str(meta["model"])):
                trained_with = str(meta["odometry"])
                controls = [c for c in config.controls if c != "plane" or noise_base]  # plane needs poses
                deltas = [*sources, *controls, *(_noise_name(n) for n in config.pose_noise if noise_base)]
                for delta in deltas:
                    dataset = _delta_dataset(config, meta, delta, trained_with, noise_base)
                    key = f"{name}|Δ={delta}"
                    shifts: list[torch.Tensor] | None = [] if key not in errors else None
                    evaluation = _score(network, meta, dataset, targets, key, seed, config, device, shifts)
                    if shifts is not None:
                        errors[key] = _error(config, meta, shifts, sources, references)
                        if errors[key][1] > 0.999:  # every pixel without Δ: reported, not scored as 0
                            notes.append(
                                f"{name} with Δ from {delta}: {100 * errors[key][1]:.1f} % of the pixels have no valid "
                                "Δ; not scored"
                            )
                    if errors[key][1] > 0.999:
                        continue
                    evaluations.setdefault(key, []).append(evaluation)
                    if seed == config.seeds[0]:
                        variants_of.append((name, delta, trained_with))
            else:
                dataset = _dataset(config, meta, None)
                evaluations.setdefault(name, []).append(
                    _score(network, meta, dataset, targets, name, seed, config, device)
                )
            task.advance()
    finally:
        task.close()

    images = sorted({im for evs in evaluations.values() for ev in evs for im in ev.images})
    bootstrap = SeedBlockBootstrap(
        images, config.bootstrap, config.bootstrap_seed, config.confidence, metric, config.block_frames
    )
    units = {key: Unit(evs) for key, evs in evaluations.items()}
    baselines = {name: (units[name], bootstrap.estimate(units[name])) for name in config.baselines if name in units}
    variants = []
    for name, delta, trained_with in variants_of:
        key = f"{name}|Δ={delta}"
        unit = units[key]
        variant = Variant(name, delta, trained_with, unit, *errors[key], estimate=bootstrap.estimate(unit))
        if delta != trained_with:
            variant.versus_trained = bootstrap.difference(unit, units[f"{name}|Δ={trained_with}"])
        temporal = _temporal_of(name)
        if temporal in units:
            variant.versus_temporal = bootstrap.difference(unit, units[temporal])
        variants.append(variant)
    undecidable = bootstrap.undecidable_reason(len(config.seeds))
    if undecidable:
        notes.append(f"nothing can be decided from this test: {undecidable}. Nothing is marked")
    summary = RobustnessSummary(str(config.out_dir), metric, variants, baselines, undecidable, 0.0, notes)
    write_report(config, summary)
    summary.seconds = time.perf_counter() - started
    return summary


def _noise_name(level: tuple[float, float]) -> str:
    return f"noise {100 * level[0]:g} cm {level[1]:g} deg"


def _noise_base(config: RobustnessConfig, notes: list[str]) -> str | None:
    """The pose source the noise is added to, or None (no noise levels, or no poses store to read)."""
    if not config.pose_noise and "plane" not in config.controls:
        return None
    if config.poses_path is None:
        notes.append("pose_noise and the plane control skipped: the stores were given by path without --poses")
        return None
    first = SequencesStore.open(config.sequences_path).recordings[0]
    try:
        held = PosesStore.open(config.poses_path).recording(first).sources
    except (StoreError, KeyError):
        raise RobustnessError(
            f"pose_noise needs the poses store of these recordings, and {config.poses_path} is not one (it lacks "
            f"{first}): pass --poses (the output of `croptrail refine`), or set robustness.pose_noise to []. Nothing "
            "was written."
        ) from None
    if config.noise_source in held:
        return config.noise_source
    if "refined" in held:
        notes.append(f"{config.poses_path} holds no {config.noise_source!r} poses: the noise is added to 'refined'")
        return "refined"
    raise RobustnessError(
        f"{config.poses_path} holds neither {config.noise_source!r} nor 'refined' poses (it has {', '.join(held)}): "
        "set robustness.noise_source to one of those."
    )


def _delta_dataset(
    config: RobustnessConfig, meta: dict[str, Any], delta: str, trained_with: str, noise_base: str | None
) -> Dataset[dict[str, Any]]:
    """The samples with the Δ ``delta`` names: a pose source's cached Δ, a control of the trained-with Δ, or Δ from
    noise-injected poses."""
    if delta in CONTROLS:
        return RegistrationControl(_dataset(config, meta, trained_with), delta, config.shuffle_seed)
    if delta.startswith("noise ") or delta == "plane":
        level = (0.0, 0.0) if delta == "plane" else next(n for n in config.pose_noise if _noise_name(n) == delta)
        assert noise_base is not None and config.poses_path is not None
        return NoisyPoseRegistration(
            _dataset(config, meta, None), config.raw_path, config.sequences_path, config.poses_path, config.spacing,
            noise_base, level[0], level[1], config.noise_seed, flat=delta == "plane",
        )  # fmt: skip
    return _dataset(config, meta, delta)


def _temporal_of(experiment: str) -> str:
    """The T experiment of an ST one's family and spacing: st-atte-random-refined -> t-atte-random."""
    parts = experiment.split("-")
    return "-".join(["t", parts[1], parts[2]])


def _sources(config: RobustnessConfig, registration: RegistrationStore, sequences: SequencesStore) -> list[str]:
    held = sorted({g.split("/")[0] for g in registration.names if g.endswith(f"/{config.spacing}")})
    wanted = config.sources if config.sources is not None else held
    missing = [s for s in wanted if s not in held]
    if missing:
        raise RobustnessError(
            f"{registration.path} holds no {config.spacing} registration for pose source(s) {', '.join(missing)} "
            f"(it has {', '.join(held) or 'none'}): choose among those (robustness.sources), or re-run `croptrail "
            "register` with them."
        )
    for source in wanted:
        try:
            check_matches(registration, sequences, source, config.spacing)
        except StoreError as exc:
            raise RobustnessError(str(exc)) from None
    return list(wanted)


def _folders(
    config: RobustnessConfig, raw: RawStore, sequences: SequencesStore
) -> dict[tuple[str, int], tuple[Path, dict[str, Any]]]:
    root = config.checkpoints_dir
    wanted = [(n, s) for n in [*config.experiments, *config.baselines] for s in config.seeds]
    missing = [root / n / seed_folder(s) for n, s in wanted if not (root / n / seed_folder(s) / MODEL_JSON).is_file()]
    if missing:
        raise RobustnessError(
            f"no trained folder at {', '.join(str(p) for p in missing[:6])}{' ...' if len(missing) > 6 else ''} "
            f"({len(missing)} of {len(wanted)}): the test reads <checkpoints>/<experiment>/seed<k>/ for every "
            "experiment, baseline and seed. Train them (`dvc repro`, or `croptrail train --experiment NAME --seed K "
            "--out <checkpoints>/NAME/seedK`), or drop them from robustness.experiments / baselines / seeds."
        )
    folders = {}
    bad = []
    for name, seed in wanted:
        path = root / name / seed_folder(seed)
        meta = read_meta(path)
        if meta["preset"] != config.preset:
            bad.append(f"{path} (trained for the {meta['preset']!r} preset, this test is {config.preset!r})")
        elif str(meta["spacing"]) != config.spacing:
            bad.append(f"{path} (trained on {meta['spacing']} spacing, this test is on {config.spacing})")
        elif (why := trained_elsewhere(path, meta, raw, sequences)) is not None:
            bad.append(why)
        check_classes(path, meta, [r.attrs.class_names for r in raw.recordings()], raw.path)
        folders[(name, seed)] = (path, meta)
    if bad:
        raise RobustnessError(
            f"refusing to test {len(bad)} model(s) on {sequences.path} and {raw.path}: "
            + "; ".join(bad[:6])
            + ". A model is tested only on the stores it was trained on (its eval recordings were held out of its "
            "training), for its own preset and spacing. Re-train it on these stores, or point --checkpoints at the "
            "folders trained on them."
        )
    return folders


def _dataset(config: RobustnessConfig, meta: dict[str, Any], source: str | None) -> Dataset[dict[str, Any]]:
    registration = config.registration_path if source is not None else None
    sample_source = SequenceSource(
        config.raw_path, config.sequences_path, registration, config.spacing, config.split, source or "refined"
    )
    return network_dataset(sample_source, str(meta["model"]), [int(v) for v in meta["size"]], rgb_resize_of(meta))


def _score(
    network: torch.nn.Module,
    meta: dict[str, Any],
    dataset: Dataset[dict[str, Any]],
    targets: list[tuple[str, int]],
    name: str,
    seed: int,
    config: RobustnessConfig,
    device: torch.device,
    shifts: list[torch.Tensor] | None = None,
) -> Evaluation:
    """The model's evaluation on ``dataset``; with ``shifts`` given, the Δ of every sample it was fed is appended to
    it on the way (the registration error is measured on the same pass: reading the samples is most of the cost)."""
    classes = list(meta["classes"])

    def keep(batch: dict[str, Any]) -> None:
        if shifts is not None:
            shifts.extend(batch["shift"].unbind(0))

    matrices = sample_confusions(network, str(meta["model"]), dataset, len(classes), config.batch_size, device, keep)
    if len(matrices) != len(targets):
        raise RobustnessError(f"{name} seed {seed}: {len(matrices)} predictions for {len(targets)} samples.")
    return Evaluation.of_trained(name, meta, config.spacing, matrices, list(targets), seed, meta.get("odometry"))


def _error(
    config: RobustnessConfig,
    meta: dict[str, Any],
    shifts: list[torch.Tensor],
    sources: list[str],
    references: dict[tuple[Any, ...], list[torch.Tensor]],
) -> tuple[float, float]:
    """Registration error of ``shifts`` (one Δ per sample, at the network input) against the ground truth's. The
    ground truth's Δ is read once per network input (``references``) and reused for every variant."""
    if REFERENCE not in sources:
        return float("nan"), float("nan")
    size = (str(meta["model"]), tuple(int(v) for v in meta["size"]), str(rgb_resize_of(meta)))
    if size not in references:
        reference = _dataset(config, meta, REFERENCE)
        references[size] = [reference[i]["shift"] for i in range(len(reference))]  # type: ignore[arg-type]
    return shift_error(shifts, references[size])
