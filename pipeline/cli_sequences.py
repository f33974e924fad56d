"""``croptrail sequences``: N-frame sample sequences ending on labelled frames (paper Eq. 8)."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from pipeline.app import ParamsOption, friendly_errors
from pipeline.context import stage_context
from pipeline.params import stage_config
from pipeline.progress import stderr_console


@friendly_errors
def sequences(
    raw: Annotated[str | None, typer.Option(metavar="PATH", help="Input raw.zarr (croptrail extract).")] = None,
    out: Annotated[str | None, typer.Option(metavar="PATH", help="Output sequences.zarr.")] = None,
    length: Annotated[int | None, typer.Option(help="Frames per sample, N (paper: 5).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the random spacing draws and the split order.")] = None,
    start: Annotated[
        str | None,
        typer.Option(
            metavar="clamp|drop", help="Samples reaching before frame 0: clamp them to frame 0, or drop them."
        ),
    ] = None,
    params: ParamsOption = None,
) -> None:
    """Draw sample sequences (regular and random spacing) ending on every labelled frame, with splits."""
    from stages import sequences as stage

    config = stage_config(
        "sequences",
        stage.SequencesConfig,
        params,
        {"raw": raw, "out": out, "length": length, "seed": seed, "start": start},
    )
    with stage_context(workers=1) as ctx:  # inline: sequences has no parallel work
        summary = stage.run(config, ctx)
    splits = list(next(iter(summary.samples.values())))
    table = Table(
        title=f"{summary.labelled_frames} labelled frame(s) of {summary.recordings} recording(s) -> {summary.out}",
        title_justify="left",
    )
    table.add_column("spacing")
    for name in splits:
        table.add_column(name)
    table.add_column("clamped at start" if config.start == "clamp" else "dropped at start")
    for spacing, counts in summary.samples.items():
        table.add_row(spacing, *(str(counts[s]) for s in splits), str(summary.at_start[spacing]))
    stderr_console.print(table)
    for name, recordings in summary.split_of_recording.items():
        stderr_console.print(f"  {name}: {', '.join(recordings) or '-'}", highlight=False)
