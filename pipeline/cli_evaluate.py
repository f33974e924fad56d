"""``croptrail evaluate``: the paper's Tables I-III, per-class IoU and qualitative panels from trained models."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from pipeline.app import ParamsOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import comma_list, matrix_seeds, stage_config, store_preset
from pipeline.summary import Summary


def _seeds(value: str | None, params: Path | None) -> list[int] | None:
    """``--seeds 0,1,2``; not given: params evaluate.seeds, else params train.seeds (the DVC matrix's)."""
    return matrix_seeds("evaluate", value, params)


@friendly_errors
def evaluate(
    preset: Annotated[
        str | None, typer.Option(metavar="PRESET", help="field (metric wIoU) or glasshouse (metric mIoU).")
    ] = None,
    experiments: Annotated[
        str | None,
        typer.Option(
            metavar="A,B",
            help="Experiments to evaluate, comma-separated <model>-<spacing>[-<odometry>] names (folders under "
            "--checkpoints).",
            show_default="params evaluate.experiments; unset: the paper's 12",
        ),
    ] = None,
    checkpoints: Annotated[str | None, typer.Option(metavar="PATH", help="Folder holding the trained folders.")] = None,
    raw: Annotated[
        str | None, typer.Option(metavar="PATH", help="Input raw.zarr.", show_default="data/<preset>/raw.zarr")
    ] = None,
    sequences: Annotated[
        str | None,
        typer.Option(metavar="PATH", help="Input sequences.zarr.", show_default="data/<preset>/sequences.zarr"),
    ] = None,
    registration: Annotated[
        str | None,
        typer.Option(
            metavar="PATH",
            help="Input registration.zarr, for ST models.",
            show_default="data/<preset>/registration.zarr when neither --raw nor --sequences is given",
        ),
    ] = None,
    out: Annotated[str | None, typer.Option(metavar="PATH", help="Report folder.")] = None,
    metrics: Annotated[str | None, typer.Option(metavar="PATH", help="DVC metrics JSON.")] = None,
    seeds: Annotated[
        str | None,
        typer.Option(
            metavar="A,B",
            help="Seeds of every experiment, comma-separated.",
            show_default="params evaluate.seeds, else params train.seeds",
        ),
    ] = None,
    split: Annotated[str | None, typer.Option(metavar="NAME", help="Split of sequences.zarr to evaluate on.")] = None,
    in_sample: Annotated[
        bool | None,
        typer.Option(
            "--in-sample/--held-out", help="Allow a split the models were trained or validated on (the titles say so)."
        ),
    ] = None,
    bootstrap: Annotated[int | None, typer.Option(help="Bootstrap resamples of the eval images.")] = None,
    device: Annotated[str | None, typer.Option(metavar="DEVICE", help="auto, cpu or cuda.")] = None,
    batch_size: Annotated[int | None, typer.Option(help="Samples per batch.")] = None,
    panels: Annotated[int | None, typer.Option(help="Eval samples in the qualitative figure.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
    params: ParamsOption = None,
) -> None:
    """Evaluate trained models on the eval split: Tables I-III (markdown, JSON, DVC metrics), per-class IoU, PNG panels."""  # noqa: E501 -- the --help line; typer keeps a wrapped docstring's line break
    from stages import evaluate as stage

    config = stage_config(
        "evaluate",
        stage.EvaluateConfig,
        params,
        {
            "preset": store_preset("evaluate", preset, params, raw, choose=True),
            "experiments": comma_list(experiments),
            "checkpoints": checkpoints,
            "raw": raw,
            "sequences": sequences,
            "registration": registration,
            "out": out,
            "metrics": metrics,
            "split": split,
            "seeds": _seeds(seeds, params),
            "in_sample": in_sample,
            "bootstrap": bootstrap,
            "device": device,
            "batch_size": batch_size,
            "panels": panels,
            # the params file the run used is the one compared with a registered profile (evaluate.profile)
            "params_file": str(params) if params is not None else None,
        },
    )
    with stage_context(workers=1) as ctx:  # inline: torch runs in this process
        summary = stage.run(config, ctx)
    evaluate_summary(summary).emit(as_json)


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
