"""``croptrail extract``: bags (or a published-layout folder data set) -> one raw.zarr, or a bag's topics listed."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from pipeline.app import ParamsOption, SchedulerOption, WorkersOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import stage_config
from pipeline.progress import stderr_console


@friendly_errors
def extract(
    inputs: Annotated[
        list[str] | None, typer.Argument(help="Bags, ROS2 bag folders, .mcap files, folders or globs.")
    ] = None,
    out: Annotated[str | None, typer.Option(help="Output raw.zarr store.")] = None,
    list_topics: Annotated[
        str | None,
        typer.Option("--list-topics", help="Print the topics of this bag and the role of each; extract nothing."),
    ] = None,
    stamps: Annotated[
        str | None, typer.Option(help="header (default) or receive: which time stamps to synchronise on.")
    ] = None,
    depth_scale: Annotated[
        float | None, typer.Option(help="16-bit depth units per metre (1000 = mm; TUM 5000).")
    ] = None,
    params: ParamsOption = None,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
) -> None:
    """Extract time-synchronised RGB-D frames, odometry, IMU, calibration and labels from bags into raw.zarr."""
    from stages import extract as stage

    config = stage_config(
        "extract",
        stage.ExtractConfig,
        params,
        {"inputs": inputs or None, "out": out, "stamps": stamps, "depth_scale": depth_scale},
    )
    if list_topics:
        table = Table(title=f"topics of {list_topics}", title_justify="left")
        for column in ("topic", "type", "messages", "rate [Hz]", "role"):
            table.add_column(column)
        for t in stage.list_topics(list_topics, config):
            table.add_row(t.topic, t.msgtype, str(t.count), f"{t.rate_hz:.1f}", t.role or "-")
        Console().print(table)
        return
    with stage_context(scheduler, workers) as ctx:
        summaries = stage.run(config, ctx)
    table = Table(title=f"extracted {len(summaries)} recording(s) -> {config.out}", title_justify="left")
    for column in (
        "recording",
        "frames",
        "labelled",
        "dropped",
        "colour Hz",
        "jitter ms",
        "odom coverage",
        "IMU",
        "GT",
    ):
        table.add_column(column)
    for s in summaries:
        dropped = ", ".join(f"{v} {k}" for k, v in s.dropped.items()) or "0"
        table.add_row(
            s.name,
            f"{s.frames}/{s.colour_messages}",
            str(s.labelled),
            dropped,
            f"{s.colour_rate_hz:.2f}",
            f"{s.stamp_jitter_ms:.2f}",
            f"{100 * s.odometry_coverage:.1f} %",
            str(s.imu_samples),
            "yes" if s.has_ground_truth else "no",
        )
    stderr_console.print(table)
    for s in summaries:
        for note in s.warnings:
            stderr_console.print(f"[yellow]warning:[/] {s.name}: {note}", highlight=False)
