"""``croptrail simulate``: synthetic RGB-D robot recordings written as real bags (the embedded data set)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pipeline.app import ParamsOption, SchedulerOption, WorkersOption, friendly_errors
from pipeline.context import stage_context
from pipeline.help import ParamsKey
from pipeline.params import DEFAULT_PRESET, param_value, stage_config
from pipeline.summary import Summary, jsonable


@friendly_errors
def simulate(
    preset: Annotated[
        str | None,
        typer.Option(metavar="PRESET", help="Scene preset: field (SB20-like) or glasshouse (BUP20-like)."),
    ] = None,
    out: Annotated[str | None, typer.Option(metavar="PATH", help="Output folder of bags.")] = None,
    bag_format: Annotated[
        str | None,
        typer.Option(
            "--format", metavar="FORMAT", help="Bag format: ros1, mcap or sqlite3.", show_default=ParamsKey("format")
        ),
    ] = None,
    recordings: Annotated[int | None, typer.Option(help="Number of recordings (bags).")] = None,
    duration: Annotated[float | None, typer.Option(help="Seconds per recording.")] = None,
    width: Annotated[int | None, typer.Option(help="Image width (multiple of 16).")] = None,
    height: Annotated[int | None, typer.Option(help="Image height (multiple of 16).")] = None,
    fps: Annotated[float | None, typer.Option(help="Camera rate in Hz.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of every random choice.")] = None,
    speed: Annotated[
        float | None, typer.Option(help="Robot speed in m/s.", show_default="per preset: field 0.4, glasshouse 0.2")
    ] = None,
    preview: Annotated[
        str | None,
        typer.Option(metavar="PATH", help="Write a contact sheet PNG of a few frames here.", show_default="none"),
    ] = None,
    variant: Annotated[
        str | None,
        typer.Option(
            metavar="NUISANCE",
            help="One nuisance only (a study's data set): shadow, robot, blur, exposure or glare keeps that one as "
            "params simulate.nuisances / colour.cast_shadows configure it and switches the others off; clean: none.",
            show_default="every nuisance as configured",
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
    params: ParamsOption = None,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
) -> None:
    """Write synthetic RGB-D robot recordings (with odometry, IMU, labels, ground truth) as real bags."""
    from stages import simulate as stage
    from stages.simulate.config import NUISANCES

    config = stage_config(
        "simulate",
        stage.SimulateConfig,
        params,
        {
            "preset": preset,
            "out": out,
            "format": bag_format,
            "recordings": recordings,
            "duration": duration,
            "width": width,
            "height": height,
            "fps": fps,
            "seed": seed,
            "speed": speed,
            "preview": preview,
            "variant": variant,
        },
        preset=param_value("simulate", "preset", params, preset) or DEFAULT_PRESET,
    )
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
