"""``croptrail register``: cached shift matrices Δ and target depth for every pair of every sample."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from pipeline.app import ParamsOption, SchedulerOption, WorkersOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import stage_config
from pipeline.progress import stderr_console


def _names(value: str | None) -> list[str] | None:
    return None if value is None else [v.strip() for v in value.split(",") if v.strip()]


@friendly_errors
def register(
    raw: Annotated[str | None, typer.Option(metavar="PATH", help="Input raw.zarr (croptrail extract).")] = None,
    poses: Annotated[str | None, typer.Option(metavar="PATH", help="Input poses.zarr (croptrail refine).")] = None,
    sequences: Annotated[
        str | None, typer.Option(metavar="PATH", help="Input sequences.zarr (croptrail sequences).")
    ] = None,
    out: Annotated[str | None, typer.Option(metavar="PATH", help="Output registration.zarr.")] = None,
    sources: Annotated[
        str | None,
        typer.Option(metavar="A,B", help="Pose sources, comma-separated, of wheel, refined, kiss_icp, gt."),
    ] = None,
    spacings: Annotated[
        str | None, typer.Option(metavar="A,B", help="Spacing modes of sequences.zarr, comma-separated.")
    ] = None,
    device: Annotated[
        str | None, typer.Option(metavar="cpu|cuda|auto", help="Where Δ is computed. With cuda use --workers 1.")
    ] = None,
    params: ParamsOption = None,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
) -> None:
    """Compute and cache the registration (Δ, z_j) of every consecutive frame pair of every sample, per pose source."""
    from stages import register as stage

    config = stage_config(
        "register",
        stage.RegisterConfig,
        params,
        {
            "raw": raw,
            "poses": poses,
            "sequences": sequences,
            "out": out,
            "sources": _names(sources),
            "spacings": _names(spacings),
            "device": device,
        },
    )
    with stage_context(scheduler, workers) as ctx:
        summary = stage.run(config, ctx)
    table = Table(
        title=f"registered {summary.pairs} pair(s) in {summary.seconds:.1f} s ({summary.pairs_per_second:.1f} pairs/s "
        f"on {summary.device}) -> {summary.out}",
        title_justify="left",
    )
    for column in ("source", "spacing", "samples", "valid pixels"):
        table.add_column(column)
    for key, fraction in summary.valid_fraction.items():
        source, spacing = key.split("/")
        table.add_row(source, spacing, str(summary.samples[spacing]), f"{100 * fraction:.1f} %")
    stderr_console.print(table)
    if summary.static_pairs:
        stderr_console.print(
            f"  {summary.static_pairs} static pair(s) (no camera motion: identity registration)", highlight=False
        )
    for note in summary.warnings:
        stderr_console.print(f"[yellow]warning:[/] {note}", highlight=False)
