"""``croptrail sequences``: N-frame sample sequences ending on labelled frames (paper Eq. 8)."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from pipeline.context import stage_context
from pipeline.options import Common, config_options
from pipeline.params import ParamsError, layout_config
from pipeline.summary import Summary, jsonable

#: The split names the later stages read: train and val (croptrail train), eval (croptrail evaluate).
SPLIT_NAMES = ("train", "val", "eval")


def parse_splits(text: str | None) -> dict[str, object] | None:
    """``--splits train=rest,val=1,eval=1`` -> params sequences.splits (whole recordings per split)."""
    if text is None:
        return None
    counts: dict[str, int | str] = {}
    for part in text.split(","):
        name, sep, value = part.strip().partition("=")
        name, value = name.strip(), value.strip()
        if not sep or not name or not value:
            raise ParamsError(
                f"--splits {text!r}: write NAME=COUNT pairs separated by commas, e.g. train=rest,val=1,eval=1 "
                "(COUNT a number of recordings, or rest for one split)."
            )
        if name not in SPLIT_NAMES:
            raise ParamsError(
                f"--splits {text!r}: unknown split {name!r}; the stages read {', '.join(SPLIT_NAMES)} "
                "(train and val: croptrail train, eval: croptrail evaluate)."
            )
        if name in counts:
            raise ParamsError(f"--splits {text!r}: split {name!r} is given twice.")
        if value == "rest":
            counts[name] = "rest"
        elif value.isdigit():
            counts[name] = int(value)
        else:
            raise ParamsError(f"--splits {text!r}: {name}={value!r} is neither a number of recordings nor rest.")
    return {"by": "recording", "counts": counts}


@config_options("sequences", common=("preset",))
def sequences(
    overrides: dict[str, Any],
    common: Common,
    splits: Annotated[
        str | None,
        typer.Option(
            metavar="NAME=N,...",
            help="Whole recordings per split, e.g. train=rest,val=1,eval=1 (one split may take the rest).",
            show_default="params sequences.splits",
        ),
    ] = None,
) -> None:
    """Draw sample sequences (regular and random spacing) ending on every labelled frame, with splits."""
    from stages import sequences as stage

    given = {**overrides, "splits": parse_splits(splits)}
    config = layout_config("sequences", stage.SequencesConfig, common.params, given, common.preset)
    with stage_context(workers=1) as ctx:  # inline: sequences has no parallel work
        summary = stage.run(config, ctx)
    names = list(next(iter(summary.samples.values())))
    shown = Summary({"command": "sequences", **jsonable(summary)})
    shown.table(
        f"{summary.labelled_frames} labelled frame(s) of {summary.recordings} recording(s) -> {summary.out}",
        ("spacing", *names, "clamped at start" if config.start == "clamp" else "dropped at start"),
        [
            [spacing, *(str(counts[s]) for s in names), str(summary.at_start[spacing])]
            for spacing, counts in summary.samples.items()
        ],
    )
    for name, recordings in summary.split_of_recording.items():
        shown.line(f"  {name}: {', '.join(recordings) or '-'}")
    shown.warnings.extend(summary.warnings)
    shown.emit(common.as_json)
