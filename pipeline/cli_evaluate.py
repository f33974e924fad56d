"""``croptrail evaluate``: the paper's Tables I-III, per-class IoU and qualitative panels from trained models."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from pipeline.app import ParamsOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import ParamsError, read_params, stage_config
from pipeline.progress import stderr_console


def _names(value: str | None) -> list[str] | None:
    return None if value is None else [v.strip() for v in value.split(",") if v.strip()]


def _seeds(value: str | None, params: Path | None) -> list[int] | None:
    """``--seeds 0,1,2``; not given: params evaluate.seeds, else params train.seeds (the DVC matrix's)."""
    if value is not None:
        try:
            return [int(v) for v in value.split(",") if v.strip()]
        except ValueError:
            raise ParamsError(f"--seeds {value!r}: give comma-separated integers, e.g. 0,1,2.") from None
    values, _ = read_params(params)
    if "seeds" in (values.get("evaluate") or {}):
        return None
    seeds = (values.get("train") or {}).get("seeds")
    return list(seeds) if isinstance(seeds, list) else None


@friendly_errors
def evaluate(
    preset: Annotated[str | None, typer.Option(help="field (wIoU) | glasshouse (mIoU).")] = None,
    experiments: Annotated[
        str | None,
        typer.Option(help="Trained folders to evaluate, comma-separated (default: params evaluate.experiments)."),
    ] = None,
    checkpoints: Annotated[
        str | None, typer.Option(help="Folder holding the trained folders (default checkpoints/<preset>).")
    ] = None,
    raw: Annotated[str | None, typer.Option(help="raw.zarr (default data/<preset>/raw.zarr).")] = None,
    sequences: Annotated[
        str | None, typer.Option(help="sequences.zarr (default data/<preset>/sequences.zarr).")
    ] = None,
    registration: Annotated[
        str | None,
        typer.Option(
            help="registration.zarr, for ST models (default data/<preset>/registration.zarr when neither --raw nor "
            "--sequences is given)."
        ),
    ] = None,
    out: Annotated[str | None, typer.Option(help="Report folder (default reports/evaluate/<preset>).")] = None,
    metrics: Annotated[
        str | None, typer.Option(help="DVC metrics JSON (default metrics/evaluate/<preset>.json).")
    ] = None,
    seeds: Annotated[
        str | None, typer.Option(help="Seeds of every experiment, comma-separated (default: params train.seeds).")
    ] = None,
    split: Annotated[str | None, typer.Option(help="Split to evaluate on (default eval).")] = None,
    in_sample: Annotated[
        bool | None,
        typer.Option(
            "--in-sample/--held-out", help="Allow a split the models were trained or validated on (the titles say so)."
        ),
    ] = None,
    bootstrap: Annotated[
        int | None, typer.Option(help="Bootstrap resamples of the eval images (default 1000).")
    ] = None,
    device: Annotated[str | None, typer.Option(help="auto | cpu | cuda")] = None,
    batch_size: Annotated[int | None, typer.Option(help="Samples per batch.")] = None,
    panels: Annotated[int | None, typer.Option(help="Eval samples in the qualitative figure.")] = None,
    params: ParamsOption = None,
) -> None:
    """Evaluate trained models on the eval split: Tables I-III (markdown, JSON, DVC metrics), per-class IoU, PNG panels."""  # noqa: E501 -- the --help line; typer keeps a wrapped docstring's line break
    from stages import evaluate as stage

    config = stage_config(
        "evaluate",
        stage.EvaluateConfig,
        params,
        {
            "preset": preset,
            "experiments": _names(experiments),
            "checkpoints": checkpoints,
            "raw": raw,
            "sequences": sequences,
            "registration": registration,
            "out": out,
            "metrics": metrics,
            "split": split,
            "seeds": _seeds(seeds, params),
            "in_sample": in_sample,
            "bootstrap": bootstrap,
            "device": device,
            "batch_size": batch_size,
            "panels": panels,
        },
    )
    with stage_context(workers=1) as ctx:  # inline: torch runs in this process
        summary = stage.run(config, ctx)
    tables = summary.tables
    name = "wIoU" if summary.metric == "wiou" else "mIoU"
    title = f"Table I, {config.preset}: {name} [%], mean over seeds ± half the 95 % interval over eval images"
    if tables.in_sample:
        title = f"IN-SAMPLE ({config.split!r} split) " + title
    table = Table(title=escape(title), title_justify="left")
    for column in ("model", name, "sd seeds", "Δ_BL"):
        table.add_column(column)
    base = tables.table1.get("unet")
    for model, unit in tables.table1.items():
        est = tables.cell(unit)
        delta = "-"
        if base is not None and model != "unet":
            d = tables.diff(unit, base)
            delta = f"{100 * d.mean:+.1f} ± {100 * d.half:.1f}" + (" *" if d.excludes_zero else "")
        sd = "-" if est.sd != est.sd else f"{100 * est.sd:.1f}"
        table.add_row(model, f"{100 * est.mean:.1f} ± {100 * est.half:.1f}", sd, delta)
    stderr_console.print(table)
    for model, where, est in tables.st_minus_t:
        stderr_console.print(
            f"  {model} − its T twin ({where}): {100 * est.mean:+.1f} ± {100 * est.half:.1f}"
            f"{' (interval excludes 0)' if est.excludes_zero else ''}",
            highlight=False,
        )
    stderr_console.print(
        f"  {len(summary.evaluations)} evaluation(s) in {summary.seconds:.0f} s; tables: {summary.out}/tables.md, "
        f"metrics: {summary.metrics}",
        highlight=False,
    )
    for note in summary.warnings:
        stderr_console.print(f"[yellow]note:[/] {escape(note)}", highlight=False)
