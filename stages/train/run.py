"""The train stage: check the inputs -> seed -> Lightning fit (best + last checkpoints, early stopping, dvclive)
-> model.json and a curves plot. A killed run leaves last.ckpt; ``resume=True`` continues from it.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import math
import os
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint, RichProgressBar

from data_schema.storage.atomic import output_lock
from data_schema.store import software_version
from models.base import count_parameters
from models.deeplab import ATROUS_RATES, aspp_rates
from models.trained import BEST, FORMAT, LAST, MODEL_JSON, check_input_size
from models.trained.convergence import assess
from stages.options import resume_keys
from stages.runtime import NullProgress, Progress, StageContext
from stages.train.artifacts import DVCLIVE, prepare_out_dir, write_json
from stages.train.config import TrainConfig
from stages.train.curves import plot_curves
from stages.train.data import SequenceDataModule, TrainingInputs, check_inputs, per_process_samples, rank_seed
from stages.train.errors import TrainError
from stages.train.module import History, SegmentationTask
from stages.train.speed import apply_speed_options, check_precision

#: Config keys that must not change when a run is resumed (declared on TrainConfig's fields: they define the
#: network or its data).
RESUME_KEYS = resume_keys(TrainConfig)


@dataclass
class TrainSummary:
    out: str
    experiment: str
    model: str
    preset: str
    monitor: str
    best_epoch: int
    best: dict[str, float]
    epochs_run: int
    #: optimizer steps taken
    steps: int
    stopped_early: bool
    resumed: bool
    samples: dict[str, int]
    parameters: int
    seconds: float
    warnings: list[str] = field(default_factory=list)


def run(config: TrainConfig, ctx: StageContext | None = None) -> TrainSummary:
    """Train one model; ``ctx.progress_bar`` shows Lightning's rich progress bar on stderr (the CLI's choice)."""
    ctx = ctx or StageContext.inline()
    progress, progress_bar = ctx.progress, ctx.progress_bar
    started = time.perf_counter()
    inputs = check_inputs(config)
    world = process_count(config)
    check_processes(config, inputs, world)
    batches = batches_per_epoch(config, inputs.samples[config.train_split], world)
    check_budget(config, batches)
    check_precision(config.precision, _on_gpu(config))  # TrainError naming the device and its choices
    # Under DDP every process runs this function (Lightning's launcher re-runs the command; torchrun and SLURM
    # start them all): only the first prepares the folder, logs and writes; the others train and validate.
    first = world == 1 or launch_rank() == 0  # one process (a SLURM array task, a stray RANK): it writes
    if not first:
        progress = NullProgress()
    for note in inputs.warnings:
        progress.log(f"warning: {note}")
    # The first process holds --out's lock (.NAME.lock beside it) from preparing the folder to model.json: a
    # second run on the same folder gets OutputLockedError naming this one; a killed run's lock is taken over.
    with output_lock(config.out_dir) if first else contextlib.nullcontext():
        return _fit(
            config,
            inputs,
            world=world,
            batches=batches,
            first=first,
            progress=progress,
            progress_bar=progress_bar,
            started=started,
        )


@dataclass
class _Fitting:
    """The Lightning objects of one training and what the summary reads from them."""

    trainer: L.Trainer
    history: History
    early: EarlyStopping
    logger: Any
    monitor: str


def _fit(
    config: TrainConfig,
    inputs: TrainingInputs,
    *,
    world: int,
    batches: int,
    first: bool,
    progress: Progress,
    progress_bar: bool,
    started: float,
) -> TrainSummary:
    """:func:`run` after the checks: prepare ``--out``, fit, write model.json and the curves."""
    out = config.out_dir
    resume_from = _resume_point(config, inputs, first=first, progress=progress)
    if config.threads:
        torch.set_num_threads(config.threads)
    if torch.cuda.is_available():
        torch.set_float32_matmul_precision("high")
    with _quiet_lightning():
        L.seed_everything(config.seed, workers=True, verbose=False)
        task = _task(config, inputs, batches)
        check_input_size(task.model, config.size[1], config.size[0])  # ModelError (which sizes work) before any batch
        apply_speed_options(task.model, config.channels_last, config.compile, progress.log)
        parameters = count_parameters(task.model)
        _announce(config, inputs, batches=batches, parameters=parameters, progress=progress)
        fitting = _trainer(config, world=world, first=first, resumed=resume_from is not None, progress_bar=progress_bar)
        fitting.trainer.fit(task, datamodule=SequenceDataModule(config, inputs), ckpt_path=resume_from)
    trainer, history, early, monitor = fitting.trainer, fitting.history, fitting.early, fitting.monitor
    position = (int(trainer.current_epoch), int(trainer.global_step))
    if config.strategy == "ddp_spawn" and first and (out / LAST).exists():
        position = _recover_spawned(out / LAST, history, early)
    if not trainer.is_global_zero:
        return _summary(config, inputs, history, position, resume_from, parameters, started, monitor, early)
    if not (out / BEST).exists():
        raise TrainError(
            f"training {config.exp.name} ended without a validation, so there is no {BEST} in {out}: "
            + (
                f"give steps >= val_every_steps={config.validation_steps}."
                if config.steps
                else f"run at least val_every={config.val_every} epoch(s)."
            )
        )
    summary = _summary(config, inputs, history, position, resume_from, parameters, started, monitor, early)
    _finish_dvclive(fitting.logger, summary)
    plot_curves(
        out / DVCLIVE, config.exp.name, config.seed, monitor, history.best(monitor), _curves_note(config, batches)
    )
    meta = _meta(config, inputs, task, summary, history)
    if world > 1:
        meta["distributed"] = _distributed(config, inputs, world)
    write_json(out / MODEL_JSON, meta)
    return summary


def _resume_point(config: TrainConfig, inputs: TrainingInputs, *, first: bool, progress: Progress) -> Path | None:
    """The checkpoint to resume from, if any; the first process prepares ``--out`` (and checks the resume)."""
    out = config.out_dir
    if first:
        resume_from = prepare_out_dir(out, config.resume)
    else:
        resume_from = out / LAST if config.resume and (out / LAST).exists() else None
    if resume_from is not None and first:
        _check_resume(resume_from, config, inputs)
        (out / MODEL_JSON).unlink(missing_ok=True)  # "finished" again only when the resumed run finishes
        progress.log(f"resuming from {resume_from}")
    elif config.resume:
        progress.log(f"nothing to resume in {out} (no {LAST}): starting a fresh run")
    return resume_from


def _task(config: TrainConfig, inputs: TrainingInputs, batches: int) -> SegmentationTask:
    """The network, its loss and its optimiser's schedule."""
    return SegmentationTask(
        model_name=config.model,
        num_classes=inputs.num_classes,
        preset=config.preset,
        width=config.width,
        class_names=inputs.class_names,
        class_weights=inputs.weights,
        class_frequencies=inputs.frequencies,
        lr=config.lr,
        step_size=config.step_size,
        gamma=config.gamma,
        decay_steps=config.schedule_steps(batches),
        levels=config.levels,
        gate=config.gate,
        rounding=config.rounding,
        output_stride=config.output_stride,
        atrous_rates=list(aspp_rates(config.output_stride, config.size[1], config.size[0])),
        config=config.model_dump(mode="json"),
    )


def _announce(
    config: TrainConfig, inputs: TrainingInputs, *, batches: int, parameters: int, progress: Progress
) -> None:
    budget = (
        f"{config.steps} steps ({config.steps / batches:.1f} epochs of {batches} batches)"
        if config.steps
        else f"{config.epochs} epochs of {batches} batches"
    )
    progress.log(
        f"training {config.exp.name} seed {config.seed} ({parameters / 1e6:.2f} M parameters) for {budget} on "
        f"{inputs.samples[config.train_split]} samples, validating on {inputs.samples[config.val_split]}; classes "
        f"{inputs.class_names}, weights {[round(w, 3) for w in inputs.weights]}"
    )


def _trainer(config: TrainConfig, *, world: int, first: bool, resumed: bool, progress_bar: bool) -> _Fitting:
    """Lightning's trainer with the best/last checkpoints, early stopping, the history and (first process) dvclive."""
    out = config.out_dir
    history = History()
    monitor = f"val/{config.metric}"
    checkpoint = ModelCheckpoint(
        dirpath=out,
        filename=Path(BEST).stem,
        monitor=monitor,
        mode="max",
        save_top_k=1,
        save_last=True,
        auto_insert_metric_name=False,
        enable_version_counter=False,
    )
    early = EarlyStopping(monitor="val/loss", mode="min", patience=config.patience, check_on_train_epoch_end=False)
    callbacks: list[Any] = [history, checkpoint, early]
    if progress_bar:
        callbacks.append(RichProgressBar(leave=True, console_kwargs={"stderr": True}))
    from dvclive.lightning import DVCLiveLogger  # imported late: it pulls in dvc's machinery

    logger: Any = DVCLiveLogger(experiment=_file_live(out / DVCLIVE, resume=resumed)) if first else False
    if config.steps is not None:  # a step budget: validation every k steps, across epoch boundaries
        length: dict[str, Any] = {
            "max_steps": config.steps,
            "max_epochs": config.epochs or -1,
            "check_val_every_n_epoch": None,
            "val_check_interval": config.validation_steps,
        }
    else:
        length = {"max_epochs": config.epochs, "check_val_every_n_epoch": config.val_every}
    trainer = L.Trainer(
        default_root_dir=str(out),
        accelerator=config.accelerator,
        devices=config.devices,
        strategy=config.strategy,
        num_nodes=config.num_nodes,
        precision=config.precision,
        sync_batchnorm=world > 1 and _on_gpu(config),  # SyncBatchNorm runs on GPUs only
        use_distributed_sampler=False,  # SequenceDataModule shards the splits itself (no padded validation)
        num_sanity_val_steps=0,
        logger=logger,
        callbacks=callbacks,
        **length,
        limit_train_batches=config.max_train_batches or 1.0,
        limit_val_batches=config.max_val_batches or 1.0,
        deterministic=config.deterministic,
        enable_progress_bar=progress_bar,
        enable_model_summary=False,
        log_every_n_steps=1,
    )
    return _Fitting(trainer, history, early, logger, monitor)


def batches_per_epoch(config: TrainConfig, train_samples: int, processes: int = 1) -> int:
    """Optimizer steps per epoch: the batches of one process's share of the training split (all of it without DDP;
    with DDP every process takes one step per batch of its share, and the steps are the same on every process)."""
    batches = max(1, math.ceil(per_process_samples(train_samples, processes) / config.batch_size))
    return min(batches, config.max_train_batches) if config.max_train_batches else batches


def process_count(config: TrainConfig) -> int:
    """Training processes: 1 without a DDP strategy, else devices per node x nodes (``devices: auto`` counts the
    GPUs on a GPU accelerator, 1 on the CPU, as Lightning does)."""
    if not config.strategy.startswith("ddp"):
        return 1
    auto = torch.cuda.device_count() if _on_gpu(config) else 1
    return max(1, auto if config.devices == "auto" else config.devices) * config.num_nodes


def check_processes(config: TrainConfig, inputs: TrainingInputs, world: int) -> None:
    """DDP gives each process its share of both splits; a split smaller than the process count leaves a process
    without samples (and the others waiting for it): refused before any process is launched."""
    if world == 1:
        return
    small = {s: inputs.samples[s] for s in (config.train_split, config.val_split) if inputs.samples[s] < world}
    if small:
        raise TrainError(
            f"DDP with {world} processes (devices={config.devices} x num_nodes={config.num_nodes}, strategy "
            f"{config.strategy}) needs at least {world} samples per split, but "
            + ", ".join(f"the {s!r} split of {inputs.sequences}/{config.spacing} has {n}" for s, n in small.items())
            + ": every process needs its own share. Use fewer devices (--devices, --num-nodes), train without DDP "
            "(--strategy auto), or give the split more recordings (params sequences.splits)."
        )


def launch_rank() -> int:
    """This process's global rank as its launcher announces it before training starts: ``RANK`` (torchrun),
    ``SLURM_PROCID`` (srun), or ``NODE_RANK`` / ``LOCAL_RANK`` (Lightning's own launcher); 0 for the process
    that launches the others, and without DDP."""
    for name in ("RANK", "SLURM_PROCID"):
        if os.environ.get(name, "").isdigit():
            return int(os.environ[name])
    return int(os.environ.get("NODE_RANK", "0") or 0) + int(os.environ.get("LOCAL_RANK", "0") or 0)


def _recover_spawned(last: Path, history: History, early: EarlyStopping) -> tuple[int, int]:
    """``ddp_spawn`` trains in spawned copies of the trainer: this process's callbacks never ran. Their state, the
    epoch and the step come back from the last checkpoint (saved after the last validation, with the callbacks'
    states)."""
    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    states = ckpt.get("callbacks", {})
    for callback in (history, early):
        if callback.state_key in states:
            callback.load_state_dict(states[callback.state_key])
    epochs = ckpt.get("loops", {}).get("fit_loop", {}).get("epoch_progress", {}).get("current", {}).get("processed")
    return int(ckpt.get("epoch", 0) if epochs is None else epochs), int(ckpt.get("global_step", 0))


def _on_gpu(config: TrainConfig) -> bool:
    return config.accelerator in ("gpu", "cuda") or (config.accelerator == "auto" and torch.cuda.is_available())


def _distributed(config: TrainConfig, inputs: TrainingInputs, world: int) -> dict[str, Any]:
    """model.json's record of a DDP training: processes, each one's share of the splits, and each one's seed."""
    val = inputs.samples[config.val_split]
    return {
        "processes": world,
        "strategy": config.strategy,
        "num_nodes": config.num_nodes,
        "train_samples_per_process": per_process_samples(inputs.samples[config.train_split], world),
        "val_samples_per_process": [len(range(r, val, world)) for r in range(world)],
        "rank_seeds": [rank_seed(config.seed, r) for r in range(world)],
    }


def check_budget(config: TrainConfig, batches: int) -> None:
    """Steps and epochs both given: the epoch cap must leave room for the step budget."""
    if config.steps is not None and config.epochs is not None and config.epochs * batches < config.steps:
        raise TrainError(
            f"train.steps={config.steps} and train.epochs={config.epochs} conflict for {config.exp.name}: its "
            "training split "
            f"gives {batches} batch(es) per epoch, so {config.epochs} epoch(s) stop after {config.epochs * batches} "
            "steps, "
            "before the step budget. The length of a run is one or the other: set epochs to null (params "
            "train.epochs) to "
            f"train for {config.steps} steps, or leave steps out to train for {config.epochs} epochs. Nothing was "
            "written."
        )


def summary_batches(config: TrainConfig, summary: TrainSummary) -> int:
    return batches_per_epoch(config, summary.samples[config.train_split])


def _summary(
    config: TrainConfig,
    inputs: TrainingInputs,
    history: History,
    position: tuple[int, int],
    resume_from: Path | None,
    parameters: int,
    started: float,
    monitor: str,
    early: EarlyStopping,
) -> TrainSummary:
    best = history.best(monitor)
    return TrainSummary(
        out=str(config.out_dir),
        experiment=config.exp.name,
        model=config.model,
        preset=config.preset,
        monitor=monitor,
        best_epoch=-1 if best is None else int(best["epoch"]),
        best={} if best is None else dict(best["metrics"]),
        epochs_run=position[0],
        steps=position[1],
        stopped_early=early.stopped_epoch > 0,
        resumed=resume_from is not None,
        samples=dict(inputs.samples),
        parameters=parameters,
        seconds=time.perf_counter() - started,
        warnings=list(inputs.warnings),
    )


def _meta(
    config: TrainConfig, inputs: TrainingInputs, task: SegmentationTask, summary: TrainSummary, history: History
) -> dict[str, Any]:
    hparams = {k: v for k, v in dict(task.hparams).items() if k != "config"}
    verdict = assess(history.entries, summary.monitor)
    return {
        "format": FORMAT,
        "name": config.exp.name,
        "experiment": config.exp.name,
        "seed": config.seed,
        "model": config.model,
        "preset": config.preset,
        "classes": inputs.class_names,
        "num_classes": inputs.num_classes,
        "class_pixels": inputs.counts,
        "class_frequencies": inputs.frequencies,
        "class_weights": inputs.weights,
        "width": config.width,
        "size": list(config.size),
        "rgb_resize": config.rgb_resize,
        "spacing": config.spacing,
        "odometry": config.odometry if config.registered else None,
        "uses_registration": config.registered,
        "monitor": summary.monitor,
        "best": {"epoch": summary.best_epoch, "metrics": summary.best},
        "epochs_run": summary.epochs_run,
        "steps": summary.steps,
        "budget": {
            "steps": config.steps,
            "epochs": config.epochs,
            "batches_per_epoch": summary_batches(config, summary),
            "decay_steps": hparams.get("decay_steps"),
            "gamma": config.gamma,
        },
        "stopped_early": summary.stopped_early,
        "convergence": verdict.as_dict(),
        "deviations": deviations(config),
        "history": history.entries,
        "samples": summary.samples,
        "parameters": summary.parameters,
        "seconds": round(summary.seconds, 2),
        "checkpoint": BEST,
        "hparams": hparams,
        "config": config.model_dump(mode="json"),
        "provenance": inputs.provenance,
        "software": software_version(),
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def deviations(config: TrainConfig) -> list[str]:
    """How this training's network departs from the paper's (named in model.json and evaluate's tables)."""
    notes = []
    if config.model == "deeplabv3":
        rates = aspp_rates(config.output_stride, config.size[1], config.size[0])
        standard = ATROUS_RATES[config.output_stride]
        if rates != standard:
            side = min(config.size) // config.output_stride
            notes.append(
                f"DeepLabV3 ASPP rates {list(rates)} instead of {list(standard)}: at {config.size[0]}x{config.size[1]} "
                f"and output stride {config.output_stride} the feature map's short side is {side}"
            )
    return notes


def _check_resume(last: Path, config: TrainConfig, inputs: TrainingInputs) -> None:
    try:
        ckpt = torch.load(last, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for damaged files
        raise TrainError(
            f"cannot resume from {last} ({type(exc).__name__}: {exc}); start afresh without --resume."
        ) from None
    hparams = ckpt.get("hyper_parameters", {})
    before = hparams.get("config") or {}
    now = config.model_dump(mode="json")
    changed = [k for k in RESUME_KEYS if k in before and before[k] != now[k]]
    if changed:
        raise TrainError(
            f"cannot resume {last}: it was trained with {', '.join(f'{k}={before[k]!r}' for k in changed)}, now "
            f"{', '.join(f'{k}={now[k]!r}' for k in changed)}. Resume with the same settings, or start afresh "
            "without --resume."
        )
    weights = hparams.get("class_weights")
    if weights is not None and not all(
        math.isclose(a, b, rel_tol=1e-9) for a, b in zip(weights, inputs.weights, strict=False)
    ):
        raise TrainError(
            f"cannot resume {last}: the training labels changed since it was written (other class frequencies). "
            "Start afresh without --resume."
        )


def _file_live(folder: Path, resume: bool) -> Any:
    """A dvclive ``Live`` used as a plain file logger (metrics.json, plots/metrics/*.tsv, params.yaml).

    Stock ``Live()`` looks for the DVC repository around the working directory: it runs ``dvc init`` in a git
    repository that has none, fails in a git repository without commits (scmrepo "Empty git repo", dvclive 3.49),
    and prepares DVC experiments. The train stage is a DVC stage itself (its outputs and metrics are declared
    in dvc.yaml), so none of that is wanted: the repository hook is skipped.
    """
    from dvclive.live import Live

    class FileLive(Live):
        def _init_dvc(self) -> None:
            self._dvc_file = self._init_dvc_file()
            self._save_dvc_exp = False

    return FileLive(dir=str(folder), save_dvc_exp=False, dvcyaml=False, report=None, resume=resume)


def _curves_note(config: TrainConfig, batches: int) -> str:
    """What the curves' title says about the run: width, network input and budget."""
    length = f"{config.steps}-step budget" if config.steps else f"{config.epochs}-epoch budget"
    return f"width {config.width:g}, {config.size[0]}x{config.size[1]} input, {length}, {batches} batches per epoch"


def _finish_dvclive(logger: Any, summary: TrainSummary) -> None:
    live = logger.experiment
    live.summary["best"] = {"epoch": summary.best_epoch, **{k.replace("val/", ""): v for k, v in summary.best.items()}}
    live.make_summary()


@contextlib.contextmanager
def _quiet_lightning() -> Iterator[None]:
    """Lightning's info lines (GPU available, ...) and its hints for tiny data sets are noise here."""
    loggers = [
        logging.getLogger(n)
        for n in (
            "lightning.pytorch.utilities.rank_zero",
            "lightning.pytorch.accelerators.cuda",
            "lightning.fabric.utilities.seed",
            "lightning.pytorch",
        )
    ]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.WARNING)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*does not have many workers.*")
        warnings.filterwarnings("ignore", message=r".*smaller than the logging interval.*")
        warnings.filterwarnings("ignore", message=r".*Checkpoint directory .* exists and is not empty.*")
        warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)` is deprecated.*")
        try:
            yield
        finally:
            for lg, level in zip(loggers, levels, strict=True):
                lg.setLevel(level)
