"""``croptrail extract``: bags (or a published BUP20/SB20 data set folder) -> one raw.zarr, or a bag's topics listed."""

from __future__ import annotations

import dataclasses
import json
import textwrap
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from pipeline.context import stage_context
from pipeline.options import Common, config_options
from pipeline.params import stage_config
from pipeline.summary import Summary, SummaryTable, fit_table, jsonable

_TOPIC_COLUMNS = ("topic", "type", "messages", "rate [Hz]", "role")


@config_options("extract", common=("workers", "scheduler"))
def extract(
    overrides: dict[str, Any],
    common: Common,
    inputs: Annotated[
        list[str] | None,
        typer.Argument(
            metavar="BAG",
            help="Bags, ROS2 bag folders, .mcap files, folders or globs.",
            show_default="with --preset: data/bags/<preset>",
        ),
    ] = None,
    list_topics: Annotated[
        bool,
        typer.Option(
            "--list-topics", help="Print the topics of the bags given (type, count, rate, role); extract nothing."
        ),
    ] = False,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the summary (or with --list-topics the topics) as one JSON object.")
    ] = False,
) -> None:
    """Extract time-synchronised RGB-D frames, odometry, IMU, calibration and labels from bags into raw.zarr.

    Topics are found by type and name; --list-topics shows which topic plays which role. To choose one:

    a params file with extract: {topics: {color: /cam/color/image_raw, depth: /cam/depth/image_raw, odom: /odom}}

    and --params FILE (roles: color, depth, labels, camera_info, odom, ground_truth, imu).
    """
    from stages import extract as stage

    config = stage_config(
        "extract",
        stage.ExtractConfig,
        common.params,
        {**overrides, "inputs": None if list_topics else (inputs or None)},
    )
    if list_topics:
        _print_topics(stage.list_topics_of(list(inputs or []), config), as_json)
        return
    with stage_context(common.scheduler, common.workers) as ctx:
        result = stage.run(config, ctx)
    extract_summary(result).emit(as_json)


def extract_summary(result: Any) -> Summary:
    """The extract summary (``stages.extract.ExtractSummary``): a table per recording, what was replaced, notes."""
    setup = result.setup
    summary = Summary(
        {
            "command": "extract",
            "out": result.out,
            "recordings": jsonable(list(result)),
            "replaced": None,
            "preset": setup.preset,
            "preset_from": setup.source,
        }
    )
    rows = [
        [
            s.name,
            f"{s.frames}/{s.colour_messages}",
            str(s.labelled),
            ", ".join(f"{v} {k}" for k, v in s.dropped.items()) or "0",
            f"{s.colour_rate_hz:.2f}",
            f"{s.stamp_jitter_ms:.2f}",
            f"{100 * s.odometry_coverage:.1f} %",
            str(s.imu_samples),
            "yes" if s.has_ground_truth else "no",
        ]
        for s in result
    ]
    columns = ("recording", "frames", "labelled", "dropped", "color Hz", "jitter ms", "odom coverage", "IMU", "GT")
    summary.table(f"extracted {len(rows)} recording(s) -> {result.out}", columns, rows)
    if result.replaced is not None:
        old = result.replaced
        summary.data["replaced"] = jsonable(old)
        summary.line(
            f"replaced the raw store at {old.path} ({len(old.recordings)} recording(s)); "
            + (f"not in the new store: {', '.join(old.dropped)}" if old.dropped else "every old recording is in it")
        )
    masked = [s for s in result if s.robot_pixels]
    if masked:
        pixels = sorted({s.robot_pixels for s in masked})
        summary.line(  # short: a summary line is not wrapped (tests/test_cli_width.py)
            f"robot mask in {len(masked)} recording(s), {'/'.join(map(str, pixels))} px per frame: labels under it "
            "ignored"
        )
    if setup.preset is not None:
        summary.line(f"setup: {setup.preset} (from the {setup.source})")
    else:
        summary.line("setup: no preset (classes of neither field nor glasshouse)")
        summary.warnings.append(
            "the store records no preset: pass --preset field or glasshouse to train, refine, sequences, register "
            "and evaluate (fusion levels, metric and report folders follow it)"
        )
    summary.warnings.extend(f"{s.name}: {note}" for s in result for note in s.warnings)
    return summary


def usability(topics: list[Any]) -> tuple[bool, str]:
    """Whether extract can use a bag with these topics, in one line saying what it found and what to set."""
    from stages.extract.discovery import NEEDED_ROLES, OPTIONAL_ROLES, how_to_name_topics, missing_roles

    roles = {t.role: t.topic for t in topics if t.role}
    missing = missing_roles(roles)
    if missing:
        wanted = ", ".join(NEEDED_ROLES[m] for m in missing)
        return False, f"extract cannot use it: it has no {wanted} topic. " + how_to_name_topics(missing)
    if "odom" not in roles and "tf" in roles:
        roles["odom"] = roles["tf"]
    found = [what for role, what in {**NEEDED_ROLES, **OPTIONAL_ROLES}.items() if role in roles]
    absent = [what for role, what in OPTIONAL_ROLES.items() if role not in roles]
    return True, "extract can use it: " + ", ".join(found) + " (roles above)" + (
        f"; no {', '.join(absent)}" if absent else ""
    )


def _print_topics(bags: dict[str, list[Any]], as_json: bool) -> None:
    """One table per bag through the summaries' width fitting (80 columns when piped, the terminal's otherwise): a
    topic or type is never cut (the README's first step for your own bags is copying a topic from here into params);
    below it, whether extract can use the bag and, if not, which topic to set and how."""
    if as_json:
        out = {}
        for bag, topics in bags.items():
            usable, why = usability(topics)
            out[bag] = {"topics": [dataclasses.asdict(t) for t in topics], "usable": usable, "verdict": why}
        typer.echo(json.dumps(out, indent=2))
        return
    console = Console()
    for bag, topics in bags.items():
        rows = [[t.topic, t.msgtype, str(t.count), f"{t.rate_hz:.1f}", t.role or "-"] for t in topics]
        for part in fit_table(SummaryTable(f"topics of {bag}", _TOPIC_COLUMNS, rows), console.width):
            console.print(part)
        usable, why = usability(topics)
        text = "\n".join(textwrap.wrap(why, max(40, console.width - 2), initial_indent="", subsequent_indent="  "))
        console.print(escape(text) if usable else f"[yellow]{escape(text)}[/]", highlight=False, soft_wrap=True)
