"""``croptrail refine``: wheel-initialised RGB-D odometry per frame pair, gated, fused, cross-checked, reported."""

from __future__ import annotations

from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from pipeline.app import ParamsOption, SchedulerOption, WorkersOption, friendly_errors
from pipeline.context import stage_context
from pipeline.help import ParamsKey
from pipeline.params import stage_config
from pipeline.progress import stderr_console


@friendly_errors
def refine(
    raw: Annotated[str | None, typer.Option(metavar="PATH", help="Input raw.zarr (croptrail extract).")] = None,
    out: Annotated[str | None, typer.Option(metavar="PATH", help="Output poses.zarr.")] = None,
    report: Annotated[
        str | None, typer.Option(metavar="PATH", help="Report folder: refine.json, TUM files, PNG plots.")
    ] = None,
    method: Annotated[
        str | None,
        typer.Option(
            metavar="NAME",
            help="Camera-motion estimator: hybrid, intensity or point_to_plane (Open3D RGB-D odometry), "
            "icp_point_to_plane or colored_icp (ICP on depth clouds).",
        ),
    ] = None,
    delta_max: Annotated[int | None, typer.Option(help="Largest frame gap the sequences use (paper: 6).")] = None,
    downscale: Annotated[int | None, typer.Option(help="Image downscale of the RGB-D odometry stage.")] = None,
    kiss_icp: Annotated[
        bool | None,
        typer.Option(
            "--kiss-icp/--no-kiss-icp", help="Run the kiss-icp cross-check.", show_default=ParamsKey("kiss_icp.enabled")
        ),
    ] = None,
    params: ParamsOption = None,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
) -> None:
    """Refine the wheel odometry of every recording by RGB-D odometry into poses.zarr, with a report."""
    from stages import refine as stage

    overrides = {
        "raw": raw,
        "out": out,
        "report": report,
        "method": method,
        "delta_max": delta_max,
        "downscale": downscale,
    }
    config = stage_config("refine", stage.RefineConfig, params, overrides)
    if kiss_icp is not None:
        config = config.model_copy(update={"kiss_icp": config.kiss_icp.model_copy(update={"enabled": kiss_icp})})
    with stage_context(scheduler, workers) as ctx:
        summary = stage.run(config, ctx)
    gap = config.delta_max
    table = Table(
        title=f"refined {len(summary.recordings)} recording(s) -> {summary.out} "
        f"({summary.pairs_per_second:.1f} pairs/s)",
        title_justify="left",
    )
    for column in (
        "recording",
        "frames",
        "refined",
        "fallback",
        "kiss-icp",
        "vs",
        f"RPE{gap} wheel",
        f"RPE{gap} refined",
    ):
        table.add_column(column)
    for rec in summary.recordings:
        m = rec.metrics
        gate = m["gate"]["consecutive"]
        fallback = sum(v for k, v in gate["status"].items() if k.startswith("fallback"))
        table.add_row(
            rec.name,
            str(m["frames"]),
            f"{gate['status']['refined']}/{gate['pairs']}",
            str(fallback),
            m["cross_checks"]["kiss_icp"]["status"],
            m["reference"],
            _rpe(m, "wheel", gap),
            _rpe(m, "refined", gap),
        )
    stderr_console.print(table)
    if summary.report:
        stderr_console.print(
            f"report: {escape(summary.report)}/refine.json (TUM files in tum/, plots in plots/)", highlight=False
        )
    for rec in summary.recordings:
        for note in rec.warnings:
            stderr_console.print(
                f"[yellow]warning:[/] {escape(rec.name)}: {escape(note)}", highlight=False, soft_wrap=True
            )


def _rpe(metrics: dict[str, Any], source: str, gap: int) -> str:
    entry = metrics["sources"].get(source, {})
    value = entry.get("rpe", {}).get(str(gap), {}).get("translation_m", {}).get("median") if entry else None
    return "-" if value is None else f"{1000 * value:.2f} mm"
