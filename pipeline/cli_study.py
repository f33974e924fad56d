"""``croptrail study``: the registration mechanism check (glare on the labelled frames; UNet, T-Atte, ST-Atte and
ST-Atte with Δ forced to the identity), from simulation to ``reports/study/<preset>/mechanism.{md,json,png}``."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from pipeline.app import ParamsOption, SchedulerOption, WorkersOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import stage_config
from pipeline.progress import stderr_console


@friendly_errors
def study(
    preset: Annotated[
        str | None, typer.Option(metavar="PRESET", help="field (metric wIoU) or glasshouse (metric mIoU).")
    ] = None,
    data: Annotated[str | None, typer.Option(metavar="PATH", help="Folder of the study's stores and models.")] = None,
    report: Annotated[str | None, typer.Option(metavar="PATH", help="Report folder.")] = None,
    start_at: Annotated[
        str | None,
        typer.Option(
            "--start-at",
            metavar="STEP",
            help="First step: simulate, extract, refine, sequences, register, train or evaluate "
            "(earlier outputs must exist).",
        ),
    ] = None,
    odometry: Annotated[
        str | None,
        typer.Option(metavar="SOURCE", help="Pose source of the ST model's Δ: refined, gt, wheel or kiss_icp."),
    ] = None,
    params: ParamsOption = None,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
) -> None:
    """Mechanism check: does the registration carry information? Glare on labelled frames, four models, paired intervals."""  # noqa: E501 -- the --help line; typer keeps a wrapped docstring's line break
    from stages import study as stage

    config = stage_config(
        "study",
        stage.StudyConfig,
        params,
        {
            "preset": preset,
            "data": data,
            "report": report,
            "start_at": start_at,
            "odometry": odometry,
        },
    )
    with stage_context(scheduler, workers) as ctx:
        summary = stage.run(config, ctx)
    results = summary.results
    metric = results["metric"]
    name = "wIoU" if metric == "wiou" else "mIoU"
    table = Table(
        title=escape(f"mechanism check, {config.preset}: {name} [%], {results['eval_images']} eval images"),
        title_justify="left",
    )
    for column in ("model", "affected", "overall"):
        table.add_column(column)
    for row in results["rows"].values():
        cells = []
        for region in ("affected", "overall"):
            lo, hi = row[region][f"{metric}_interval"]
            cells.append(f"{100 * row[region][metric]:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]")
        table.add_row(escape(row["display"]), *cells)
    stderr_console.print(table)
    gain = results["differences"]["st-atte - t-atte"]["affected"][metric]
    stderr_console.print(
        f"  ST-Atte − T-Atte on the affected pixels: {100 * gain['difference']:+.1f} points "
        f"[{100 * gain['interval'][0]:+.1f}, {100 * gain['interval'][1]:+.1f}]; target met: "
        f"{'yes' if results['verdict']['target_met'] else 'no'}; {summary.seconds / 60:.1f} min; "
        f"report: {summary.report}/mechanism.md",
        highlight=False,
    )
    for note in summary.warnings:
        stderr_console.print(f"[yellow]note:[/] {escape(note)}", highlight=False)
