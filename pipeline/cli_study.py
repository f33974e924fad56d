"""``croptrail study``: the registration mechanism check (glare on the labelled frames; UNet, T-Atte, ST-Atte and
ST-Atte with Δ forced to the identity), from simulation to ``reports/study/<preset>/mechanism.{md,json,png}``."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from pipeline.app import ParamsOption, SchedulerOption, WorkersOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import stage_config
from pipeline.summary import Summary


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
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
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
    study_summary(summary).emit(as_json)


#: What ``--json`` keeps of the results (mechanism.json holds them all: config, software, diagnostics, load).
JSON_KEYS = ("preset", "metric", "classes", "eval_images", "eval_recordings", "rows", "differences", "verdict")


def study_summary(summary: Any) -> Summary:
    """The study summary (``stages.study.StudySummary``): the four models on the affected pixels and overall."""
    results = summary.results
    metric = results["metric"]
    name = "wIoU" if metric == "wiou" else "mIoU"
    shown = Summary(
        {
            "command": "study",
            "report": summary.report,
            "mechanism_json": f"{summary.report}/mechanism.json",
            "seconds": summary.seconds,
            "step_seconds": summary.step_seconds,
            **{k: results[k] for k in JSON_KEYS if k in results},
        }
    )
    rows = []
    for key, row in results["rows"].items():
        cells = []
        for region in ("affected", "overall"):
            lo, hi = row[region][f"{metric}_interval"]
            cells.append(f"{100 * row[region][metric]:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]")
        rows.append([key, *cells])
    shown.table(
        f"mechanism check, {results['preset']}: {name} [%] and its 95 % interval, {results['eval_images']} eval images",
        ("model", "affected pixels", "overall"),
        rows,
    )
    # the short names keep the table narrow; what each one is, one per line (the display names run to 46 characters)
    shown.lines.extend(f"  {key}: {row['display']}" for key, row in results["rows"].items())
    gain = results["differences"]["st-atte - t-atte"]["affected"][metric]
    shown.line(
        f"ST-Atte − T-Atte, affected pixels: {100 * gain['difference']:+.1f} points "
        f"[{100 * gain['interval'][0]:+.1f}, {100 * gain['interval'][1]:+.1f}]; target met: "
        f"{'yes' if results['verdict']['target_met'] else 'no'}"
    )
    shown.line(f"{summary.seconds / 60:.1f} min; report: {summary.report}/mechanism.md")
    shown.warnings.extend(summary.warnings)
    return shown
