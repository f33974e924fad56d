"""``croptrail register``: cached shift matrices Δ and target depth for every pair of every sample."""

from __future__ import annotations

from typing import Annotated

import typer

from pipeline.app import LayoutPresetOption, ParamsOption, SchedulerOption, WorkersOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import DEFAULT_PRESET, comma_list, stage_config, store_preset
from pipeline.summary import Summary, jsonable


@friendly_errors
def register(
    raw: Annotated[str | None, typer.Option(metavar="PATH", help="Input raw.zarr (croptrail extract).")] = None,
    poses: Annotated[str | None, typer.Option(metavar="PATH", help="Input poses.zarr (croptrail refine).")] = None,
    sequences: Annotated[
        str | None, typer.Option(metavar="PATH", help="Input sequences.zarr (croptrail sequences).")
    ] = None,
    out: Annotated[str | None, typer.Option(metavar="PATH", help="Output registration.zarr.")] = None,
    sources: Annotated[
        str | None,
        typer.Option(metavar="A,B", help="Pose sources, comma-separated, of wheel, refined, kiss_icp, rgbd_odom, gt."),
    ] = None,
    spacings: Annotated[
        str | None, typer.Option(metavar="A,B", help="Spacing modes of sequences.zarr, comma-separated.")
    ] = None,
    device: Annotated[
        str | None,
        typer.Option(metavar="DEVICE", help="Where Δ is computed: cpu, cuda or auto. With cuda use --workers 1."),
    ] = None,
    preset: LayoutPresetOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
    params: ParamsOption = None,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
) -> None:
    """Compute and cache the registration (Δ, z_j) of every consecutive frame pair of every sample, per pose source."""
    from stages import register as stage

    config = stage_config(
        "register",
        stage.RegisterConfig,
        params,
        {
            "raw": raw,
            "poses": poses,
            "sequences": sequences,
            "out": out,
            "sources": comma_list(sources),
            "spacings": comma_list(spacings),
            "device": device,
        },
        preset=store_preset("register", preset, params, raw) or DEFAULT_PRESET,
    )
    with stage_context(scheduler, workers) as ctx:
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
    shown.emit(as_json)
