"""``croptrail evaluate``: the paper's Tables I-III, per-class IoU and qualitative panels from trained models."""

from __future__ import annotations

from typing import Any

from data_schema.storage.location import portable
from pipeline.context import stage_context
from pipeline.options import Common, config_options
from pipeline.params import stage_config, store_preset
from pipeline.summary import Summary


@config_options("evaluate", common=("seeds",))
def evaluate(
    overrides: dict[str, Any],
    common: Common,
) -> None:
    """Evaluate trained models on the eval split: Tables I-III (markdown, JSON, DVC metrics), per-class IoU, PNG panels."""  # noqa: E501 -- the --help line; typer keeps a wrapped docstring's line break
    from stages import evaluate as stage

    config = stage_config(
        "evaluate",
        stage.EvaluateConfig,
        common.params,
        {
            **overrides,
            "preset": store_preset(
                "evaluate", overrides.get("preset"), common.params, overrides.get("raw"), choose=True
            ),
            "seeds": common.seeds,
            # the params file the run used is the one compared with a registered profile (evaluate.profile)
            "params_file": portable(common.params) if common.params is not None else None,
        },
    )
    with stage_context(workers=1) as ctx:  # inline: torch runs in this process
        summary = stage.run(config, ctx)
    evaluate_summary(summary).emit(common.as_json)


def evaluate_summary(summary: Any) -> Summary:
    """The evaluate summary (``stages.evaluate.EvaluateSummary``): Table I, ST minus T, where the reports are.

    ``--json`` carries every table as the DVC metrics file has them (percent, intervals, seed spread).
    """
    tables = summary.tables
    name = "wIoU" if summary.metric == "wiou" else "mIoU"
    shown = Summary(
        {
            "command": "evaluate",
            "preset": tables.preset,
            "out": summary.out,
            "tables_md": f"{summary.out}/tables.md",
            "metrics": summary.metrics,
            "seconds": summary.seconds,
            "evaluations": sorted(summary.evaluations),
            **tables.metrics_json(),
        }
    )
    title = f"Table I, {tables.preset}: {name} [%], mean over seeds ± half the 95 % interval over seeds and eval blocks"
    if tables.in_sample:
        title = f"IN-SAMPLE ({tables.split!r} split) " + title
    base = tables.table1.get("unet")
    rows = []
    for model, unit in tables.table1.items():
        est = tables.cell(unit)
        delta = "-"
        if base is not None and model != "unet":
            d = tables.diff(unit, base)
            delta = f"{100 * d.mean:+.1f} ± {100 * d.half:.1f}" + (" *" if d.marked else "")
        sd = "-" if est.sd != est.sd else f"{100 * est.sd:.1f}"
        rows.append([model, f"{100 * est.mean:.1f} ± {100 * est.half:.1f}", sd, delta])
    shown.table(title, ("model", name, "sd seeds", "Δ_BL"), rows)
    for model, where, est in tables.st_minus_t:
        shown.line(
            f"  {model} − its T twin ({where}): {100 * est.mean:+.1f} ± {100 * est.half:.1f}"
            f"{' (interval excludes 0)' if est.marked else ''}"
        )
    shown.line(f"{len(summary.evaluations)} evaluation(s) in {summary.seconds:.0f} s")
    shown.line(f"tables: {summary.out}/tables.md")
    shown.line(f"claims: {summary.out}/claims.md")
    shown.line(f"metrics: {summary.metrics}")
    shown.warnings.extend(summary.warnings)
    return shown
