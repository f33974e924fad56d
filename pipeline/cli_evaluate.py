"""``croptrail evaluate``: the paper's Tables I-III, per-class IoU and qualitative panels from trained models."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from pipeline.app import ParamsOption, app, friendly_errors
from pipeline.params import stage_config
from pipeline.progress import RichProgress, stderr_console


def _names(value: str | None) -> list[str] | None:
    return None if value is None else [v.strip() for v in value.split(",") if v.strip()]


@app.command()
@friendly_errors
def evaluate(
    preset: Annotated[str | None, typer.Option(help="field (wIoU) | glasshouse (mIoU).")] = None,
    experiments: Annotated[str | None, typer.Option(help="Trained folders to evaluate, comma-separated (default: params evaluate.experiments).")] = None,
    checkpoints: Annotated[str | None, typer.Option(help="Folder holding the trained folders (default checkpoints/<preset>).")] = None,
    raw: Annotated[str | None, typer.Option(help="raw.zarr (default data/<preset>/raw.zarr).")] = None,
    sequences: Annotated[str | None, typer.Option(help="sequences.zarr (default data/<preset>/sequences.zarr).")] = None,
    registration: Annotated[str | None, typer.Option(help="registration.zarr (default data/<preset>/registration.zarr).")] = None,
    out: Annotated[str | None, typer.Option(help="Report folder (default reports/evaluate/<preset>).")] = None,
    metrics: Annotated[str | None, typer.Option(help="DVC metrics JSON (default metrics/evaluate/<preset>.json).")] = None,
    split: Annotated[str | None, typer.Option(help="Split to evaluate on (default eval).")] = None,
    device: Annotated[str | None, typer.Option(help="auto | cpu | cuda")] = None,
    batch_size: Annotated[int | None, typer.Option(help="Samples per batch.")] = None,
    panels: Annotated[int | None, typer.Option(help="Eval samples in the qualitative figure.")] = None,
    params: ParamsOption = None,
) -> None:
    """Evaluate trained models on the eval split: Tables I-III (markdown, JSON, DVC metrics), per-class IoU, PNG panels."""
    from stages import evaluate as stage

    config = stage_config("evaluate", stage.EvaluateConfig, params, {
        "preset": preset, "experiments": _names(experiments), "checkpoints": checkpoints, "raw": raw,
        "sequences": sequences, "registration": registration, "out": out, "metrics": metrics, "split": split,
        "device": device, "batch_size": batch_size, "panels": panels,
    })
    with RichProgress() as progress:
        summary = stage.run(config, None, progress)
    tables = summary.tables
    name = "wIoU" if summary.metric == "wiou" else "mIoU"
    table = Table(title=escape(f"Table I, {config.preset}: {name} [%]"), title_justify="left")
    for column in ("model", name, "Δ_BL"):
        table.add_column(column)
    base = tables.table1.get("unet")
    for model, ev in tables.table1.items():
        delta = "-" if base is None or model == "unet" else f"{100 * (ev.score(summary.metric) - base.score(summary.metric)):+.1f}"
        table.add_row(model, f"{100 * ev.score(summary.metric):.1f}", delta)
    stderr_console.print(table)
    stderr_console.print(f"  {len(summary.evaluations)} evaluation(s) in {summary.seconds:.0f} s; tables: {summary.out}/tables.md, "
                         f"metrics: {summary.metrics}", highlight=False)
    for note in summary.warnings:
        stderr_console.print(f"[yellow]note:[/] {escape(note)}", highlight=False)
