"""``croptrail train``: one model (UNet, DeepLabV3, T-/ST-GRU, T-/ST-Atte) trained from the cached stores."""

from __future__ import annotations

from typing import Annotated, Any

import typer
from pydantic import ValidationError
from rich.markup import escape

from data_schema.errors import pydantic_message
from pipeline.context import stage_context
from pipeline.options import Common, config_options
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


def _replace(model: Any, config: Any, **changes: Any) -> Any:
    try:
        return model.model_validate({**config.model_dump(mode="python"), **changes})
    except ValidationError as exc:
        raise ParamsError(f"train parameters: {'; '.join(pydantic_message(e) for e in exc.errors())}") from None


def _loader_workers(value: int | None, deprecated: int | None) -> int | None:
    if deprecated is not None:
        stderr_console.print("warning: --num-workers is now --loader-workers (torch DataLoader processes).")
    return value if value is not None else deprecated


@config_options("train")
def train(
    overrides: dict[str, Any],
    common: Common,
    deprecated_num_workers: Annotated[
        int | None, typer.Option("--num-workers", hidden=True, help="Old name of --loader-workers.")
    ] = None,
    progress_bar: Annotated[bool, typer.Option("--progress/--no-progress", help="Show the rich progress bar.")] = True,
) -> None:
    """Train UNet, DeepLabV3, T-GRU, ST-GRU, T-Atte or ST-Atte on raw + sequences (+ registration) stores."""
    from stages import train as stage

    given = dict(overrides)
    given["preset"] = store_preset("train", given.get("preset"), common.params, given.get("raw"), choose=True)
    given["num_workers"] = _loader_workers(given.get("num_workers"), deprecated_num_workers)
    config = stage_config("train", stage.TrainConfig, common.params, given)
    # a length given on the command line replaces the params file's other one (--epochs 3 over train.steps: 3 epochs)
    epochs, steps = given.get("epochs"), given.get("steps")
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
        train_summary(summary, config.seed).emit(common.as_json)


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
