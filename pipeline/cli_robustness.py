"""``croptrail robustness``: trained ST models scored with Δ swapped at test time (pose sources and controls)."""

from __future__ import annotations

from typing import Any

from pipeline.context import stage_context
from pipeline.options import Common, config_options
from pipeline.params import stage_config, store_preset
from pipeline.summary import Summary, points


@config_options("robustness", common=("seeds",))
def robustness(
    overrides: dict[str, Any],
    common: Common,
) -> None:
    """Score trained ST models with Δ from every pose source, Δ = identity and Δ shuffled, beside T and UNet."""
    from stages import robustness as stage

    given = {
        **overrides,
        "preset": store_preset("robustness", overrides.get("preset"), common.params, overrides.get("raw")),
        "seeds": common.seeds,
    }
    config = stage_config("robustness", stage.RobustnessConfig, common.params, given)
    with stage_context(workers=1) as ctx:
        summary = stage.run(config, ctx)
    shown = Summary({"command": "robustness", "out": summary.out, "metric": summary.metric})
    rows = []
    for v in summary.variants:
        assert v.estimate is not None
        versus = v.versus_temporal
        rows.append(
            [
                v.experiment,
                v.delta,
                "-" if v.error_px != v.error_px else f"{v.error_px:.2f}",
                f"{100 * v.estimate.mean:.1f}",
                "-" if versus is None else points(versus),
            ]
        )
    shown.table(
        f"registration test ({summary.metric}) -> {summary.out}/registration.md",
        ("experiment", "Δ", "error px", summary.metric, "- T model"),
        rows,
    )
    shown.data["variants"] = [
        {"experiment": v.experiment, "delta": v.delta, "error_px": v.error_px, "score": v.estimate.to_json()}
        for v in summary.variants
        if v.estimate is not None
    ]
    shown.warnings.extend(summary.warnings)
    shown.emit(common.as_json)
