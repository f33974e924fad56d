"""The sequences stage: labelled frames of raw.zarr -> N-frame samples per spacing mode -> sequences.zarr.

Reads only the small per-frame arrays of the raw store (labelled flags, stamps), never images, so it
runs in seconds in this process: the context's executor is not used.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from data_schema.provenance import EXTRACT_RUN_KEY, provenance_inputs, raw_fingerprint
from data_schema.raw import RawStore
from data_schema.sequences import SequencesRootAttrs, SequencesWriter, SpacingAttrs, SpacingSamples
from data_schema.store import create_store, read
from stages.runtime import StageContext
from stages.sequences.config import SequencesConfig, SplitConfig
from stages.sequences.errors import SequencesError
from stages.sequences.sampling import Draw, draw_frames, order_recordings, split_counts


@dataclass
class SequencesSummary:
    out: str
    recordings: int
    labelled_frames: int
    #: spacing -> split -> samples
    samples: dict[str, dict[str, int]]
    #: spacing -> samples clamped at the recording start (policy clamp) or dropped (policy drop)
    at_start: dict[str, int]
    split_of_recording: dict[str, list[str]]
    warnings: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class _Recording:
    index: int
    name: str
    frames: int
    labelled: NDArray[np.int64]
    stamp_ns: NDArray[np.int64]


def run(config: SequencesConfig, ctx: StageContext | None = None) -> SequencesSummary:
    ctx = ctx or StageContext.inline()
    raw = RawStore.open(config.raw)
    recordings = _read_recordings(raw)
    notes = [
        f"recording {r.name} has no labelled frame: it yields no samples" for r in recordings if not len(r.labelled)
    ]
    for note in notes:
        ctx.progress.log(f"warning: {note}")
    split_names = config.splits.names
    frame_split = _assign_splits(config.splits, recordings, config.seed, config.raw)
    _check_labelled(config.splits, split_names, recordings, frame_split, config.raw)
    task = ctx.progress.task(f"sequences for {len(recordings)} recording(s)", total=len(config.spacings))
    groups: dict[str, SpacingSamples] = {}
    at_start: dict[str, int] = {}
    for spacing, mode in config.spacings.items():
        parts = []
        edge = 0
        for rec in recordings:
            draw = draw_frames(
                rec.labelled,
                length=config.length,
                delta_max=mode.delta_max,
                variants=mode.variants,
                seed=config.seed,
                spacing=spacing,
                recording=rec.name,
                start=config.start,
            )
            split = np.array([frame_split[rec.index].get(int(f), -1) for f in draw.target], dtype=np.int64)
            keep = split >= 0
            # samples that reach before frame 0: clamped (kept, counted) or dropped (the draws that are missing)
            edge += (
                len(rec.labelled) * mode.variants - len(draw.target)
                if config.start == "drop"
                else int((draw.clamped > 0).sum())
            )
            parts.append((rec.index, _subset(draw, keep), split[keep]))
        groups[spacing] = _concat(parts, config.length)
        at_start[spacing] = edge
        task.advance()
    task.close()

    total = {s: len(g.frames) for s, g in groups.items()}
    if not any(total.values()):
        raise SequencesError(
            f"{config.raw}: no sample could be drawn — no recording has a labelled frame"
            + (" with enough frames before it (start policy 'drop')" if config.start == "drop" else "")
            + ". Check the label topic of the bags (croptrail extract --list-topics) or use start: clamp."
        )
    extract_run = raw_fingerprint(raw.store)
    provenance = {
        "config": config.model_dump(mode="json"),
        "inputs": provenance_inputs(raw=raw.store),
        EXTRACT_RUN_KEY: extract_run,
    }
    root_attrs = SequencesRootAttrs(recordings=[r.name for r in recordings], splits=split_names)
    with create_store(config.out, "sequences", provenance=provenance, root_attrs=root_attrs.to_attrs()) as writer:
        for spacing, mode in config.spacings.items():
            attrs = SpacingAttrs(
                delta_max=mode.delta_max,
                seed=config.seed,
                length=config.length,
                variants=mode.variants,
                start_policy=config.start,
            )
            SequencesWriter(writer).spacing(spacing, attrs, groups[spacing])
    samples = {s: {name: int((g.split == k).sum()) for k, name in enumerate(split_names)} for s, g in groups.items()}
    by_split: dict[str, list[str]] = {name: [] for name in split_names}
    for rec in recordings:
        for k in sorted(set(frame_split[rec.index].values())):
            by_split[split_names[k]].append(rec.name)
    for name, members in by_split.items():
        # val with one recording only picks the best checkpoint; a train or eval split of one recording cannot
        # show recording-to-recording variation
        if len(members) < 2 and name != "val":
            note = (
                f"split {name!r} holds {len(members)} recording(s): with fewer than 2, evaluate cannot tell "
                "recording-to-recording variation from an effect and marks nothing (give it more recordings: "
                "--splits, params sequences.splits, or more data)"
            )
            notes.append(note)
            ctx.progress.log(f"warning: {note}")
    return SequencesSummary(
        out=config.out,
        recordings=len(recordings),
        labelled_frames=sum(len(r.labelled) for r in recordings),
        samples=samples,
        at_start=at_start,
        split_of_recording=by_split,
        warnings=notes,
    )


def _read_recordings(raw: RawStore) -> list[_Recording]:
    out = []
    for k, recording in enumerate(raw.recordings()):
        name = recording.name
        labeled = np.asarray(read(recording.labeled), dtype=bool)
        out.append(
            _Recording(
                k,
                name,
                len(labeled),
                np.flatnonzero(labeled).astype(np.int64),
                np.asarray(read(recording.stamp_ns), dtype=np.int64),
            )
        )
    return out


def _subset(draw: Draw, keep: NDArray[np.bool_]) -> Draw:
    return Draw(draw.frames[keep], draw.target[keep], draw.variant[keep], draw.clamped[keep])


def _concat(parts: list[tuple[int, Draw, NDArray[np.int64]]], length: int) -> SpacingSamples:
    frames = [d.frames for _, d, _ in parts] or [np.zeros((0, length), np.int32)]
    return SpacingSamples(
        recording=np.concatenate([np.full(len(d.target), r, np.int32) for r, d, _ in parts] or [np.zeros(0, np.int32)]),
        frames=np.concatenate(frames).astype(np.int32),
        split=np.concatenate([s.astype(np.uint8) for _, _, s in parts] or [np.zeros(0, np.uint8)]),
        variant=np.concatenate([d.variant for _, d, _ in parts] or [np.zeros(0, np.int32)]).astype(np.int32),
        clamped=np.concatenate([d.clamped for _, d, _ in parts] or [np.zeros(0, np.uint8)]).astype(np.uint8),
    )


# ------------------------------------------------------------------------------------------- splits


def _assign_splits(cfg: SplitConfig, recordings: list[_Recording], seed: int, where: str) -> list[dict[int, int]]:
    """Per recording: labelled frame -> split index (frames left out are absent)."""
    if cfg.by == "recording":
        names = [r.name for r in recordings]
        if cfg.counts is not None:
            counts = _fixed_counts(cfg.counts, recordings, where)
        else:
            assert cfg.fractions is not None
            counts = split_counts(len(names), list(cfg.fractions.values()))
        if any(len(r.labelled) for r in recordings):  # else nothing can be drawn at all: run() says so
            _check_empty(cfg, counts, len(names), where)
        order = order_recordings(names, seed)
        split_of: dict[str, int] = {}
        start = 0
        for k, n in enumerate(counts):
            for name in order[start : start + n]:
                split_of[name] = k
            start += n
        return [{int(f): split_of[r.name] for f in r.labelled} for r in recordings]
    return _splits_from_lists(cfg, recordings, where)


def _check_empty(cfg: SplitConfig, counts: list[int], n: int, where: str) -> None:
    """A split that asks for recordings (a share > 0, or the rest) but gets none is refused: an empty val or eval
    split would surface only in train or evaluate. A count of 0 (or a share of 0) leaves a split empty on purpose."""
    key = "counts" if cfg.counts is not None else "fractions"
    wanted: dict[str, int | float | str] = dict(cfg.counts if cfg.counts is not None else cfg.fractions or {})
    empty = [name for (name, share), got in zip(wanted.items(), counts, strict=True) if got == 0 and share != 0]
    if empty:
        asked = ", ".join(f"{k}: {v}" for k, v in wanted.items())
        raise SequencesError(
            f"split(s) {', '.join(repr(e) for e in empty)} would hold no recording: {where} holds {n} recording(s) "
            f"and params sequences.splits.{key} {{{asked}}} leave none for them. Record or simulate more recordings "
            "(params simulate.recordings), set sequences.splits.counts to numbers that fit (e.g. {train: rest, val: 1, "
            "eval: 1}), or give a split 0 to leave it empty on purpose."
        )


def _fixed_counts(wanted: Mapping[str, int | str], recordings: list[_Recording], where: str) -> list[int]:
    """Recordings per split from ``splits.counts`` (one split may take the rest)."""
    fixed = sum(int(n) for n in wanted.values() if n != "rest")
    n = len(recordings)
    if fixed > n or (fixed < n and "rest" not in wanted.values()):
        ask = ", ".join(f"{k}: {v}" for k, v in wanted.items())
        raise SequencesError(
            f"params sequences.splits.counts {{{ask}}} asks for {fixed} recording(s), but {where} holds {n}. "
            + (
                "Record or simulate more recordings (params simulate.recordings), or ask for fewer "
                "(sequences --splits train=rest,val=1,eval=1, or params sequences.splits.counts)."
                if fixed > n
                else "Give one split the rest (e.g. train: rest), or list counts that add up to the recordings."
            )
        )
    return [n - fixed if v == "rest" else int(v) for v in wanted.values()]


def _check_labelled(
    cfg: SplitConfig, names: list[str], recordings: list[_Recording], frame_split: list[dict[int, int]], where: str
) -> None:
    """A split given explicitly (counts or lists) must hold labelled frames: samples end on them."""
    if cfg.counts is None and cfg.by != "list":
        return
    for k, name in enumerate(names):
        if cfg.counts is not None and cfg.counts.get(name) in (0, "rest"):
            continue
        labelled = sum(1 for rec in recordings for s in frame_split[rec.index].values() if s == k)
        if labelled == 0:
            unlabelled = [r.name for r in recordings if not len(r.labelled)]
            raise SequencesError(
                f"split {name!r} of {where} has no labelled frame"
                + (f" (recordings without labels: {', '.join(unlabelled)})" if unlabelled else "")
                + ": it would hold no sample, so nothing could be trained or evaluated on it. Give it recordings "
                "with labels (params sequences.splits), or check the label topic of the bags."
            )


def _splits_from_lists(cfg: SplitConfig, recordings: list[_Recording], where: str) -> list[dict[int, int]]:
    assert cfg.lists is not None
    by_name = {r.name: r for r in recordings}
    assigned: list[dict[int, int]] = [{} for _ in recordings]
    origin: dict[tuple[int, int], str] = {}
    for k, (split, entries) in enumerate(cfg.lists.items()):
        for entry in entries:
            rec, frames = _resolve_entry(entry, by_name, split, where)
            for f in frames:
                key = (rec.index, f)
                if key in origin and origin[key] != split:
                    raise SequencesError(
                        f"splits.lists: frame {f} of recording {rec.name} is in split {origin[key]!r} and in {split!r} "
                        f"(entry {entry!r}). A labelled frame belongs to one split; fix the lists."
                    )
                origin[key] = split
                assigned[rec.index][f] = k
    unlisted = [(r.name, int(f)) for r in recordings for f in r.labelled if int(f) not in assigned[r.index]]
    if unlisted and cfg.unlisted == "error":
        shown = ", ".join(f"{n}#{f}" for n, f in unlisted[:5]) + (" ..." if len(unlisted) > 5 else "")
        raise SequencesError(
            f"splits.lists leave {len(unlisted)} labelled frame(s) of {where} in no split ({shown}). List them, or "
            "set splits.unlisted: drop to leave them out."
        )
    return assigned


def _resolve_entry(entry: str, by_name: dict[str, _Recording], split: str, where: str) -> tuple[_Recording, list[int]]:
    name, sep, ref = entry, "", ""
    for mark in ("#", "@"):
        if mark in entry:
            name, sep, ref = entry.partition(mark)
            break
    rec = by_name.get(name)
    if rec is None:
        raise SequencesError(
            f"splits.lists[{split!r}] names recording {name!r} (entry {entry!r}), which {where} does not hold; "
            f"its recordings are: {', '.join(by_name)}."
        )
    if not sep:
        return rec, [int(f) for f in rec.labelled]
    try:
        value = int(ref)
    except ValueError:
        raise SequencesError(
            f"splits.lists[{split!r}] entry {entry!r}: after '{sep}' an integer is expected "
            "('name#<frame index>' or 'name@<camera stamp ns>')."
        ) from None
    if sep == "#":
        frame = value
        if not 0 <= frame < rec.frames:
            raise SequencesError(
                f"splits.lists[{split!r}] entry {entry!r}: recording {name} has frames 0..{rec.frames - 1}, "
                f"not {frame}."
            )
    else:
        hits = np.flatnonzero(rec.stamp_ns == value)
        if not len(hits):
            raise SequencesError(
                f"splits.lists[{split!r}] entry {entry!r}: recording {name} has no frame stamped {value} ns."
            )
        frame = int(hits[0])
    if frame not in set(int(f) for f in rec.labelled):
        raise SequencesError(
            f"splits.lists[{split!r}] entry {entry!r}: frame {frame} of recording {name} is not labelled; "
            "only labelled frames can end a sample."
        )
    return rec, [frame]
