"""``croptrail refine``: wheel-initialised RGB-D odometry per frame pair, gated, fused, cross-checked, reported."""

from __future__ import annotations

from typing import Any

from pipeline.context import stage_context
from pipeline.options import Common, config_options
from pipeline.params import layout_config
from pipeline.summary import Summary, jsonable


@config_options("refine", common=("preset", "workers", "scheduler"))
def refine(overrides: dict[str, Any], common: Common) -> None:
    """Refine the wheel odometry of every recording by RGB-D odometry into poses.zarr, with a report."""
    from stages import refine as stage

    config = layout_config("refine", stage.RefineConfig, common.params, overrides, common.preset)
    with stage_context(common.scheduler, common.workers) as ctx:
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
    shown.emit(common.as_json)


def _rpe(metrics: dict[str, Any], source: str, gap: int) -> str:
    entry = metrics["sources"].get(source, {})
    value = entry.get("rpe", {}).get(str(gap), {}).get("translation_m", {}).get("median") if entry else None
    return "-" if value is None else f"{1000 * value:.2f} mm"
