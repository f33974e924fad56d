"""``croptrail robustness``: trained ST models scored with Δ swapped at test time (pose sources and controls)."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from pipeline.app import ParamsOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import comma_list, matrix_seeds, stage_config, store_preset
from pipeline.summary import Summary, points


@friendly_errors
def robustness(
    preset: Annotated[
        str | None, typer.Option(metavar="PRESET", help="field or glasshouse: metric and default paths.")
    ] = None,
    experiments: Annotated[
        str | None, typer.Option(metavar="A,B", help="ST experiments to test, comma-separated.")
    ] = None,
    baselines: Annotated[
        str | None, typer.Option(metavar="A,B", help="T and still-image experiments shown as flat lines.")
    ] = None,
    seeds: Annotated[
        str | None,
        typer.Option(
            metavar="0,1,2", help="Seeds of every experiment.", show_default="params robustness.seeds, else train.seeds"
        ),
    ] = None,
    sources: Annotated[
        str | None, typer.Option(metavar="A,B", help="Pose sources of the test-time Δ (registration.zarr's).")
    ] = None,
    raw: Annotated[str | None, typer.Option(metavar="PATH", help="Input raw.zarr.")] = None,
    sequences: Annotated[str | None, typer.Option(metavar="PATH", help="Input sequences.zarr.")] = None,
    registration: Annotated[str | None, typer.Option(metavar="PATH", help="Input registration.zarr.")] = None,
    poses: Annotated[
        str | None, typer.Option(metavar="PATH", help="Input poses.zarr (the Δ from noise-injected poses).")
    ] = None,
    checkpoints: Annotated[
        str | None, typer.Option(metavar="PATH", help="Folder of <experiment>/seed<k> trained folders.")
    ] = None,
    out: Annotated[str | None, typer.Option(metavar="PATH", help="Report folder.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
    params: ParamsOption = None,
) -> None:
    """Score trained ST models with Δ from every pose source, Δ = identity and Δ shuffled, beside T and UNet."""
    from stages import robustness as stage

    overrides: dict[str, Any] = {
        "preset": store_preset("robustness", preset, params, raw),
        "experiments": comma_list(experiments),
        "baselines": comma_list(baselines),
        "seeds": matrix_seeds("robustness", seeds, params),
        "sources": comma_list(sources),
        "raw": raw,
        "sequences": sequences,
        "registration": registration,
        "poses": poses,
        "checkpoints": checkpoints,
        "out": out,
    }
    config = stage_config("robustness", stage.RobustnessConfig, params, overrides)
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
    shown.emit(as_json)
