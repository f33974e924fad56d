"""``croptrail simulate``: synthetic RGB-D robot recordings written as real bags (the embedded data set)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.context import stage_context
from pipeline.options import Common, config_options
from pipeline.params import DEFAULT_PRESET, param_value, stage_config
from pipeline.summary import Summary, jsonable


@config_options("simulate", common=("workers", "scheduler"))
def simulate(
    overrides: dict[str, Any],
    common: Common,
) -> None:
    """Write synthetic RGB-D robot recordings (with odometry, IMU, labels, ground truth) as real bags."""
    from stages import simulate as stage
    from stages.simulate.config import NUISANCES

    preset = param_value("simulate", "preset", common.params, overrides.get("preset")) or DEFAULT_PRESET
    config = stage_config("simulate", stage.SimulateConfig, common.params, overrides, preset=preset)
    with stage_context(common.scheduler, common.workers) as ctx:
        summary = stage.run(config, ctx)
    shown = Summary({"command": "simulate", "preset": config.preset, **jsonable(summary)})
    shown.table(
        f"simulated {len(summary.recordings)} {config.preset} recording(s) -> {summary.out}",
        ("bag", "frames", "labelled", "seconds", "wheel slip", "wheel drift"),
        [
            [
                Path(r.path).name,
                str(r.frames),
                str(r.labelled),
                f"{r.duration_s:.1f}",
                f"{100 * r.slip_fraction:.1f} %",
                f"{r.wheel_drift_m:.3f} m",
            ]
            for r in summary.recordings
        ],
    )
    touched = {k: sum((r.nuisance_frames or {}).get(k, 0) for r in summary.recordings) for k in NUISANCES}
    if any(touched.values()):
        shown.line("frames with nuisances: " + ", ".join(f"{k} {v}" for k, v in touched.items() if v))
    shares = [r.class_shares for r in summary.recordings if r.class_shares]
    if shares:
        mean = {k: sum(s[k] for s in shares) / len(shares) for k in shares[0]}
        shown.line("labelled pixels: " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in mean.items() if v))
    if summary.preview:
        shown.line(f"preview: {summary.preview}")
    shown.emit(common.as_json)
