"""``croptrail nuisances``: the field-nuisance study's scores (models trained clean and corrupted, tested corrupted)."""

from __future__ import annotations

from typing import Any

from pipeline.context import stage_context
from pipeline.options import Common, config_options
from pipeline.params import stage_config
from pipeline.summary import Summary, points


@config_options("nuisances", common=("seeds",))
def nuisances(
    overrides: dict[str, Any],
    common: Common,
) -> None:
    """Score models trained clean and on each nuisance's data on that nuisance's eval recordings: all labelled pixels
    and the pixels the nuisance changed, with seed-inclusive intervals (studies/nuisances/dvc.yaml runs it)."""
    from stages import nuisances as stage

    given = {**overrides, "seeds": common.seeds}
    config = stage_config("nuisances", stage.NuisancesConfig, common.params, given)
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
    shown.emit(common.as_json)
