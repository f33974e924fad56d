"""``croptrail register``: cached shift matrices Δ and target depth for every pair of every sample."""

from __future__ import annotations

from typing import Any

from pipeline.context import stage_context
from pipeline.options import Common, config_options
from pipeline.params import layout_config
from pipeline.summary import Summary, jsonable


@config_options("register", common=("preset", "workers", "scheduler"))
def register(overrides: dict[str, Any], common: Common) -> None:
    """Compute and cache the registration (Δ, z_j) of every consecutive frame pair of every sample, per pose source."""
    from stages import register as stage

    config = layout_config("register", stage.RegisterConfig, common.params, overrides, common.preset)
    with stage_context(common.scheduler, common.workers) as ctx:
        summary = stage.run(config, ctx)
    shown = Summary({"command": "register", **jsonable(summary), "pairs_per_second": summary.pairs_per_second})
    rows = []
    for key, fraction in summary.valid_fraction.items():
        source, spacing = key.split("/")
        rows.append([source, spacing, str(summary.samples[spacing]), f"{100 * fraction:.1f} %"])
    shown.table(
        f"registered {summary.pairs} pair(s) in {summary.seconds:.1f} s ({summary.pairs_per_second:.1f} pairs/s "
        f"on {summary.device}) -> {summary.out}",
        ("source", "spacing", "samples", "valid pixels"),
        rows,
    )
    if summary.static_pairs:
        shown.line(f"  {summary.static_pairs} static pair(s) (no camera motion: identity registration)")
    shown.warnings.extend(summary.warnings)
    shown.emit(common.as_json)
