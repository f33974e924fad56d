"""``croptrail nuisances``: the field-nuisance study's scores (models trained clean and corrupted, tested corrupted)."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from pipeline.app import ParamsOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import comma_list, matrix_seeds, stage_config
from pipeline.summary import Summary, points


@friendly_errors
def nuisances(
    preset: Annotated[
        str | None, typer.Option(metavar="PRESET", help="field or glasshouse: metric and data set names.")
    ] = None,
    datasets: Annotated[
        str | None,
        typer.Option(metavar="A,B", help="Data sets: clean and the nuisances (shadow, robot, blur, exposure, glare)."),
    ] = None,
    experiments: Annotated[
        str | None, typer.Option(metavar="A,B", help="Experiments of every arm, comma-separated.")
    ] = None,
    seeds: Annotated[
        str | None,
        typer.Option(metavar="0,1,2", help="Training seeds of every arm.", show_default="params nuisances.seeds"),
    ] = None,
    data: Annotated[str | None, typer.Option(metavar="PATH", help="Folder of <preset>-<variant>/ data sets.")] = None,
    checkpoints: Annotated[
        str | None, typer.Option(metavar="PATH", help="Folder of <preset>-<variant>/<experiment>/seed<k>/.")
    ] = None,
    out: Annotated[
        str | None, typer.Option(metavar="PATH", help="Report folder.", show_default="reports/<preset>")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
    params: ParamsOption = None,
) -> None:
    """Score models trained clean and on each nuisance's data on that nuisance's eval recordings: all labelled pixels
    and the pixels the nuisance changed, with seed-inclusive intervals (studies/nuisances/dvc.yaml runs it)."""
    from stages import nuisances as stage

    overrides: dict[str, Any] = {
        "preset": preset,
        "datasets": comma_list(datasets),
        "experiments": comma_list(experiments),
        "seeds": matrix_seeds("nuisances", seeds, params),
        "data": data,
        "checkpoints": checkpoints,
        "out": out,
    }
    config = stage_config("nuisances", stage.NuisancesConfig, params, overrides)
    with stage_context(workers=1) as ctx:
        summary = stage.run(config, ctx)
    shown = Summary({"command": "nuisances", "out": summary.out, "metric": summary.metric})
    rows = []
    for r in summary.results:
        for label, arm, region, est in r.differences:
            if label.startswith("st-") and " − t-" in label:
                rows.append([r.variant, arm, region, points(est)])
    shown.table(
        f"nuisance study ({summary.metric}), ST − T -> {summary.out}/nuisances.md",
        ("nuisance", "arm", "pixels", "ST − T"),
        rows,
    )
    for label, est in summary.clean_differences:
        shown.line(f"clean frames: {label} {points(est)}")
    shown.warnings.extend(summary.warnings)
    shown.emit(as_json)
