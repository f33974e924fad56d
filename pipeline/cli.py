"""The ``croptrail`` command: one sub-command per stage plus ``info``.

Every command turns a :class:`CroptrailError` into a one-paragraph message on stderr and a non-zero
exit code; tracebacks are for bugs only.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from data_schema import describe, open_store
from pipeline.app import ParamsOption, SchedulerOption, WorkersOption, app, friendly_errors
from pipeline.executor import make_executor
from pipeline.params import stage_config
from pipeline.progress import RichProgress, stderr_console


@app.command()
@friendly_errors
def info(
    store: Annotated[str, typer.Argument(help="Path of a croptrail zarr store.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of tables.")] = False,
) -> None:
    """Validate a croptrail store and summarise it (kind, version, groups, arrays, size)."""
    summary = describe(open_store(store))
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    _print_summary(summary, Console())


@app.command()
@friendly_errors
def simulate(
    preset: Annotated[
        str | None, typer.Option(help="Scene preset: field (SB20-like) or glasshouse (BUP20-like).")
    ] = None,
    out: Annotated[str | None, typer.Option(help="Output folder of bags.")] = None,
    bag_format: Annotated[str | None, typer.Option("--format", help="ros1 | mcap | sqlite3")] = None,
    recordings: Annotated[int | None, typer.Option(help="Number of recordings (bags).")] = None,
    duration: Annotated[float | None, typer.Option(help="Seconds per recording.")] = None,
    width: Annotated[int | None, typer.Option(help="Image width (multiple of 16).")] = None,
    height: Annotated[int | None, typer.Option(help="Image height (multiple of 16).")] = None,
    fps: Annotated[float | None, typer.Option(help="Camera rate in Hz.")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of every random choice.")] = None,
    speed: Annotated[float | None, typer.Option(help="Robot speed in m/s (default per preset).")] = None,
    preview: Annotated[str | None, typer.Option(help="Write a contact sheet PNG of a few frames here.")] = None,
    params: ParamsOption = None,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
) -> None:
    """Write synthetic RGB-D robot recordings (with odometry, IMU, labels, ground truth) as real bags."""
    from stages import simulate as stage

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
        },
    )
    with make_executor(scheduler, workers) as executor, RichProgress() as progress:
        summary = stage.run(config, executor, progress)
    table = Table(
        title=f"simulated {len(summary.recordings)} {config.preset} recording(s) -> {summary.out}", title_justify="left"
    )
    for column in ("bag", "frames", "labelled", "seconds", "wheel slip", "wheel drift"):
        table.add_column(column)
    for r in summary.recordings:
        table.add_row(
            Path(r.path).name,
            str(r.frames),
            str(r.labelled),
            f"{r.duration_s:.1f}",
            f"{100 * r.slip_fraction:.1f} %",
            f"{r.wheel_drift_m:.3f} m",
        )
    stderr_console.print(table)
    if summary.preview:
        stderr_console.print(f"preview: {summary.preview}")


@app.command()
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
    with make_executor(scheduler, workers) as executor, RichProgress() as progress:
        summaries = stage.run(config, executor, progress)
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


def _print_summary(summary: dict[str, Any], console: Console) -> None:
    size = summary["size_bytes"]
    console.print(
        f"[bold]{escape(summary['path'])}[/]: croptrail [cyan]{summary['kind']}[/] store, schema version {summary['version']}, "
        f"written by croptrail {summary['software']} on {summary['created']}"
        + (f", {size / 1e6:.1f} MB on disk" if size is not None else ""),
        highlight=False,
    )
    for name, group in summary["groups"].items():
        counts = ", ".join(f"{v} {k}" for k, v in group.items() if k not in ("arrays", "attrs"))
        table = Table(title=escape(f"{'/'.join(summary['levels'])} {name} ({counts})"), title_justify="left")
        # Never hide text behind an ellipsis (output is often piped, i.e. 80 columns): array names keep
        # their full width, the other cells fold onto more lines.
        table.add_column("array", no_wrap=True, min_width=max((len(p) for p in group["arrays"]), default=5))
        for column in ("dims", "shape", "dtype", "chunks", "shards", "units"):
            table.add_column(column, overflow="fold")
        for path, a in group["arrays"].items():
            table.add_row(
                path,
                ", ".join(a["dims"]),
                "x".join(map(str, a["shape"])),
                a["dtype"],
                "x".join(map(str, a["chunks"])),
                "x".join(map(str, a["shards"])) if a["shards"] else "-",
                a["units"] or "-",
            )
        console.print(table)
        if group["attrs"]:
            console.print("  " + escape("; ".join(f"{k}: {v}" for k, v in group["attrs"].items())), highlight=False)


#: Command modules of later stages; each registers its command on ``app`` when imported.
COMMAND_MODULES: list[str] = [
    "pipeline.cli_sequences",
    "pipeline.cli_register",
    "pipeline.cli_refine",
    "pipeline.cli_train",
    "pipeline.cli_evaluate",
    "pipeline.cli_study",
]

for _module in COMMAND_MODULES:
    importlib.import_module(_module)
