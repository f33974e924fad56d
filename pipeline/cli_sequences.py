"""``croptrail sequences``: N-frame sample sequences ending on labelled frames (paper Eq. 8)."""

from __future__ import annotations

from typing import Annotated

import typer

from pipeline.app import LayoutPresetOption, ParamsOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import DEFAULT_PRESET, stage_config
from pipeline.summary import Summary, jsonable


@friendly_errors
def sequences(
    raw: Annotated[str | None, typer.Option(metavar="PATH", help="Input raw.zarr (croptrail extract).")] = None,
    out: Annotated[str | None, typer.Option(metavar="PATH", help="Output sequences.zarr.")] = None,
    length: Annotated[int | None, typer.Option(help="Frames per sample, N (paper: 5).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the random spacing draws and the split order.")] = None,
    start: Annotated[
        str | None,
        typer.Option(metavar="NAME", help="Samples reaching before frame 0: clamp (to frame 0) or drop (them)."),
    ] = None,
    preset: LayoutPresetOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")] = False,
    params: ParamsOption = None,
) -> None:
    """Draw sample sequences (regular and random spacing) ending on every labelled frame, with splits."""
    from stages import sequences as stage

    config = stage_config(
        "sequences",
        stage.SequencesConfig,
        params,
        {"raw": raw, "out": out, "length": length, "seed": seed, "start": start},
        preset=preset or DEFAULT_PRESET,
    )
    with stage_context(workers=1) as ctx:  # inline: sequences has no parallel work
        summary = stage.run(config, ctx)
    splits = list(next(iter(summary.samples.values())))
    shown = Summary({"command": "sequences", **jsonable(summary)})
    shown.table(
        f"{summary.labelled_frames} labelled frame(s) of {summary.recordings} recording(s) -> {summary.out}",
        ("spacing", *splits, "clamped at start" if config.start == "clamp" else "dropped at start"),
        [
            [spacing, *(str(counts[s]) for s in splits), str(summary.at_start[spacing])]
            for spacing, counts in summary.samples.items()
        ],
    )
    for name, recordings in summary.split_of_recording.items():
        shown.line(f"  {name}: {', '.join(recordings) or '-'}")
    shown.warnings.extend(summary.warnings)
    shown.emit(as_json)
