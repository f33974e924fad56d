"""``croptrail train``: one model (UNet, DeepLabV3, T-/ST-GRU, T-/ST-Atte) trained from the cached stores."""

from __future__ import annotations

from typing import Annotated, Any

import typer
from pydantic import ValidationError
from rich.markup import escape

from data_schema.errors import pydantic_message
from pipeline.app import ParamsOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import ParamsError, stage_config, store_preset
from pipeline.progress import stderr_console
from pipeline.summary import Summary, jsonable


class ConsoleLog:
    """Progress for the train stage: its messages on stderr (Lightning's rich bar shows the batches)."""

    class _Task:
        def advance(self, amount: int = 1) -> None:
            pass

        def close(self) -> None:
            pass

    def task(self, description: str, total: int | None = None) -> ConsoleLog._Task:
        stderr_console.print(escape(description), highlight=False)
        return self._Task()

    def log(self, message: str) -> None:
        stderr_console.print(escape(message), highlight=False, soft_wrap=True)


def parse_size(value: str | None) -> list[int] | str | None:
    """``"128x96"`` -> [128, 96] (width x height); a named size (``bup20``, ``sb20``) stays a name."""
    from stages.train.config import NAMED_SIZES  # here: the stage (torch) loads only when a command runs

    if value is None:
        return None
    if value.strip().lower() in NAMED_SIZES:
        return value.strip().lower()
    try:
        width, height = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise ParamsError(
            f"--size {value!r}: write WIDTHxHEIGHT, e.g. 128x96 (both multiples of 16), or a name: "
            f"{', '.join(NAMED_SIZES)}."
        ) from None
    return [width, height]


def _devices(value: str | None) -> int | str | None:
    if value is None or value == "auto":
        return value
    try:
        return int(value)
    except ValueError:
        raise ParamsError(f"--devices {value!r}: give a number of devices or 'auto'.") from None


def _replace(model: Any, config: Any, **changes: Any) -> Any:
    try:
        return model.model_validate({**config.model_dump(mode="python"), **changes})
    except ValidationError as exc:
        raise ParamsError(f"train parameters: {'; '.join(pydantic_message(e) for e in exc.errors())}") from None


def _loader_workers(value: int | None, deprecated: int | None) -> int | None:
    if deprecated is not None:
        stderr_console.print("warning: --num-workers is now --loader-workers (torch DataLoader processes).")
    return value if value is not None else deprecated


@friendly_errors
def train(
    experiment: Annotated[
        str | None,
        typer.Option(
            metavar="NAME",
            help="Sets --model, --spacing and --odometry at once: <model>-<spacing>, plus -<odometry> for ST "
            "models, e.g. st-atte-random-refined, unet-random.",
            show_default="none: --model, --spacing, --odometry",
        ),
    ] = None,
    model: Annotated[
        str | None, typer.Option(metavar="NAME", help="unet, deeplabv3, t-gru, st-gru, t-atte or st-atte.")
    ] = None,
    spacing: Annotated[
        str | None, typer.Option(metavar="NAME", help="Spacing mode of sequences.zarr: regular or random.")
    ] = None,
    odometry: Annotated[
        str | None,
        typer.Option(
            metavar="SOURCE", help="Pose source of Δ for ST models: wheel, refined, gt, kiss_icp or rgbd_odom."
        ),
    ] = None,
    preset: Annotated[
        str | None,
        typer.Option(
            metavar="PRESET",
            help="field (SB20-like, wIoU) or glasshouse (BUP20-like, mIoU): fusion levels, metric, default paths.",
        ),
    ] = None,
    raw: Annotated[
        str | None, typer.Option(metavar="PATH", help="Input raw.zarr.", show_default="data/<preset>/raw.zarr")
    ] = None,
    sequences: Annotated[
        str | None,
        typer.Option(metavar="PATH", help="Input sequences.zarr.", show_default="data/<preset>/sequences.zarr"),
    ] = None,
    registration: Annotated[
        str | None,
        typer.Option(
            metavar="PATH",
            help="Input registration.zarr, for ST models.",
            show_default="data/<preset>/registration.zarr when neither --raw nor --sequences is given",
        ),
    ] = None,
    out: Annotated[
        str | None,
        typer.Option(
            metavar="PATH", help="Output folder.", show_default="checkpoints/<preset>/<experiment>/seed<seed>"
        ),
    ] = None,
    width: Annotated[float | None, typer.Option(help="Channel width multiplier (1.0 = paper).")] = None,
    size: Annotated[
        str | None,
        typer.Option(
            metavar="WxH", help="Network input width x height, multiples of 16 (e.g. 640x480), or bup20 / sb20."
        ),
    ] = None,
    batch_size: Annotated[int | None, typer.Option(help="Samples per batch (per device).")] = None,
    steps: Annotated[
        int | None,
        typer.Option(help="Optimizer steps: the training budget (--epochs alone: an epoch run instead)."),
    ] = None,
    epochs: Annotated[
        int | None,
        typer.Option(
            help="Epochs (without --steps: an epoch run), or a cap on the epochs of a step run.",
        ),
    ] = None,
    decay_steps: Annotated[
        int | None, typer.Option(help="StepLR: optimizer steps between learning-rate decays.")
    ] = None,
    val_every_steps: Annotated[
        int | None, typer.Option(help="Validate every k optimizer steps (step budgets).")
    ] = None,
    lr: Annotated[float | None, typer.Option(help="Adam learning rate (paper 1e-3).")] = None,
    val_every: Annotated[int | None, typer.Option(help="Validate every k epochs.")] = None,
    patience: Annotated[
        int | None, typer.Option(help="Early stopping: validations without a lower validation loss.")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of initialisation and shuffling.")] = None,
    num_workers: Annotated[
        int | None,
        typer.Option(
            "--loader-workers",
            metavar="N",
            help="torch DataLoader worker processes that read and decode samples beside the training process "
            "(0 = in it). train has no --workers: it runs in one process.",
        ),
    ] = None,
    deprecated_num_workers: Annotated[
        int | None, typer.Option("--num-workers", hidden=True, help="Old name of --loader-workers.")
    ] = None,
    cache: Annotated[bool | None, typer.Option("--cache/--no-cache", help="Keep decoded samples in memory.")] = None,
    accelerator: Annotated[
        str | None, typer.Option(metavar="NAME", help="Lightning accelerator: auto, cpu, gpu, cuda or mps.")
    ] = None,
    devices: Annotated[str | None, typer.Option(metavar="N|auto", help="Devices per node.")] = None,
    strategy: Annotated[
        str | None, typer.Option(metavar="NAME", help="auto, ddp or ddp_spawn (multi-GPU / multi-node).")
    ] = None,
    num_nodes: Annotated[int | None, typer.Option(help="Nodes for DDP.")] = None,
    precision: Annotated[
        str | None, typer.Option(metavar="NAME", help="32-true, bf16-mixed (CPU, GPU) or 16-mixed (CUDA).")
    ] = None,
    channels_last: Annotated[
        bool | None, typer.Option("--channels-last/--no-channels-last", help="Network in channels_last format.")
    ] = None,
    compile: Annotated[
        bool | None, typer.Option("--compile/--no-compile", help="torch.compile the network (eager if it cannot).")
    ] = None,
    threads: Annotated[
        int | None, typer.Option(help="torch CPU threads.", show_default="params train.threads; unset: torch's choice")
    ] = None,
    resume: Annotated[bool | None, typer.Option("--resume/--no-resume", help="Continue from <out>/last.ckpt.")] = None,
    max_train_batches: Annotated[
        int | None, typer.Option(help="At most this many batches per epoch (tiny runs).")
    ] = None,
    max_val_batches: Annotated[
        int | None, typer.Option(help="At most this many validation batches (tiny runs).")
    ] = None,
    class_weights: Annotated[
        str | None,
        typer.Option(
            metavar="NAME",
            help="Loss and wIoU class weights: data (from the training labels) or published (BUP20/SB20 yaml's).",
        ),
    ] = None,
    progress_bar: Annotated[bool, typer.Option("--progress/--no-progress", help="Show the rich progress bar.")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
    params: ParamsOption = None,
) -> None:
    """Train UNet, DeepLabV3, T-GRU, ST-GRU, T-Atte or ST-Atte on raw + sequences (+ registration) stores."""
    from stages import train as stage

    overrides: dict[str, Any] = {
        "experiment": experiment,
        "model": model,
        "spacing": spacing,
        "odometry": odometry,
        "preset": store_preset("train", preset, params, raw, choose=True),
        "raw": raw,
        "sequences": sequences,
        "registration": registration,
        "out": out,
        "width": width,
        "size": parse_size(size),
        "batch_size": batch_size,
        "steps": steps,
        "epochs": epochs,
        "decay_steps": decay_steps,
        "val_every_steps": val_every_steps,
        "lr": lr,
        "val_every": val_every,
        "patience": patience,
        "seed": seed,
        "num_workers": _loader_workers(num_workers, deprecated_num_workers),
        "cache": cache,
        "accelerator": accelerator,
        "devices": _devices(devices),
        "strategy": strategy,
        "num_nodes": num_nodes,
        "precision": precision,
        "channels_last": channels_last,
        "compile": compile,
        "threads": threads,
        "resume": resume,
        "max_train_batches": max_train_batches,
        "max_val_batches": max_val_batches,
        "class_weights": class_weights,
    }
    config = stage_config("train", stage.TrainConfig, params, overrides, flags={"num_workers": "--loader-workers"})
    # a length given on the command line replaces the params file's other one (--epochs 3 over train.steps: 3 epochs)
    if epochs is not None and steps is None and config.steps is not None:
        stderr_console.print(
            f"--epochs {epochs}: training for {epochs} epoch(s); params train.steps={config.steps} is not used",
            highlight=False,
        )
        config = _replace(stage.TrainConfig, config, steps=None, val_every_steps=None)
    elif steps is not None and epochs is None and config.epochs is not None:
        config = _replace(stage.TrainConfig, config, epochs=None)
    with stage_context(workers=1, progress=ConsoleLog(), progress_bar=progress_bar) as ctx:  # Lightning runs here
        summary = stage.run(config, ctx)
    if _first_process():  # under DDP every process returns here; one summary is enough
        train_summary(summary, config.seed).emit(as_json)


def _first_process() -> bool:
    """Whether this is the first (or only) training process: Lightning's global rank, set when training starts."""
    from lightning.pytorch.utilities.rank_zero import rank_zero_only

    return int(getattr(rank_zero_only, "rank", 0)) == 0


def train_summary(summary: Any, seed: int) -> Summary:
    """The train summary (``stages.train.TrainSummary``): the run in the title, the best validation in a table."""
    best = summary.best
    classes = [k for k in best if "/iou/" in k]
    shown = Summary(
        {
            "command": "train",
            **jsonable(summary),
            "seed": seed,
            "best_checkpoint": f"{summary.out}/best.ckpt",
            "dvclive": f"{summary.out}/dvclive",
        }
    )
    shown.table(
        f"trained {summary.experiment} ({summary.preset}, seed {seed}) in {summary.seconds:.0f} s, "
        f"{summary.steps} steps, {summary.epochs_run} epoch(s)"
        f"{' (stopped early)' if summary.stopped_early else ''} -> {summary.out}",
        ("best epoch", "val loss", "val mIoU %", "val wIoU %", *(k.split("/")[-1] for k in classes)),
        [
            [
                str(summary.best_epoch),
                f"{best.get('val/loss', float('nan')):.3f}",
                f"{100 * best.get('val/miou', float('nan')):.1f}",
                f"{100 * best.get('val/wiou', float('nan')):.1f}",
                *(f"{100 * best[k]:.1f}" for k in classes),
            ]
        ],
    )
    if classes:
        shown.line(f"{', '.join(k.split('/')[-1] for k in classes)}: validation IoU % of each class")
    shown.line(f"best checkpoint (by {summary.monitor}): {summary.out}/best.ckpt")
    shown.line(f"metrics per validation: {summary.out}/dvclive")
    shown.warnings.extend(summary.warnings)
    return shown
