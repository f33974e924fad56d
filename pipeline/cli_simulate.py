"""``croptrail simulate``: synthetic RGB-D robot recordings written as real bags (the embedded data set)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from pipeline.app import ParamsOption, SchedulerOption, WorkersOption
from pipeline.context import stage_context
from pipeline.options import config_options
from pipeline.params import DEFAULT_PRESET, param_value, stage_config
from pipeline.summary import Summary, jsonable


@config_options("simulate")
def simulate(
    overrides: dict[str, Any],
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
    params: ParamsOption = None,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
) -> None:
    """Write synthetic RGB-D robot recordings (with odometry, IMU, labels, ground truth) as real bags."""
    from stages import simulate as stage
    from stages.simulate.config import NUISANCES

    preset = param_value("simulate", "preset", params, overrides.get("preset")) or DEFAULT_PRESET
    config = stage_config("simulate", stage.SimulateConfig, params, overrides, preset=preset)
    with stage_context(scheduler, workers) as ctx:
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
    if summary.preview:
        shown.line(f"preview: {summary.preview}")
    shown.emit(as_json)
