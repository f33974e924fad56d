"""``croptrail refine``: wheel-initialised RGB-D odometry per frame pair, gated, fused, cross-checked, reported."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from pipeline.app import LayoutPresetOption, ParamsOption, SchedulerOption, WorkersOption, friendly_errors
from pipeline.context import stage_context
from pipeline.help import ParamsKey
from pipeline.params import DEFAULT_PRESET, stage_config, store_preset
from pipeline.summary import Summary, jsonable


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
    preset: LayoutPresetOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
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
    layout = store_preset("refine", preset, params, raw) or DEFAULT_PRESET  # reports under the store's preset
    config = stage_config("refine", stage.RefineConfig, params, overrides, preset=layout)
    if kiss_icp is not None:
        config = config.model_copy(update={"kiss_icp": config.kiss_icp.model_copy(update={"enabled": kiss_icp})})
    with stage_context(scheduler, workers) as ctx:
        summary = stage.run(config, ctx)
    gap = config.delta_max
    shown = Summary(
        {
            "command": "refine",
            "out": summary.out,
            "report": summary.report,
            "seconds": summary.seconds,
            "pairs_per_second": summary.pairs_per_second,
            "recordings": [{"name": r.name, "metrics": jsonable(r.metrics)} for r in summary.recordings],
        }
    )
    rows = []
    for rec in summary.recordings:
        m = rec.metrics
        gate = m["gate"]["consecutive"]
        fallback = sum(v for k, v in gate["status"].items() if k.startswith("fallback"))
        rows.append(
            [
                rec.name,
                str(m["frames"]),
                f"{gate['status']['refined']}/{gate['pairs']}",
                str(fallback),
                m["cross_checks"]["kiss_icp"]["status"],
                m["reference"],
                _rpe(m, "wheel", gap),
                _rpe(m, "refined", gap),
            ]
        )
    shown.table(
        f"refined {len(rows)} recording(s) -> {summary.out} ({summary.pairs_per_second:.1f} pairs/s)",
        ("recording", "frames", "refined", "fallback", "kiss-icp", "vs", f"RPE{gap} wheel", f"RPE{gap} refined"),
        rows,
    )
    if summary.report:
        shown.line(f"report: {summary.report}/refine.json (TUM files in tum/, plots in plots/)")
    shown.warnings.extend(f"{rec.name}: {note}" for rec in summary.recordings for note in rec.warnings)
    shown.emit(as_json)


def _rpe(metrics: dict[str, Any], source: str, gap: int) -> str:
    entry = metrics["sources"].get(source, {})
    value = entry.get("rpe", {}).get(str(gap), {}).get("translation_m", {}).get("median") if entry else None
    return "-" if value is None else f"{1000 * value:.2f} mm"
