"""Typed access to ``sequences.zarr``: the recordings and splits of the root, one group per spacing mode.

``croptrail sequences`` writes the root attributes as a :class:`SequencesRootAttrs` and each spacing
group's as a :class:`SpacingAttrs`; readers open the store with :meth:`SequencesStore.open`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from data_schema.attrs import AttrReader, extra_attrs, put
from data_schema.errors import StoreError
from data_schema.spec import WRITER_STAGE
from data_schema.store import Store, StoreWriter, ZArray, read
from data_schema.views import GroupView, StoreView

_STAGE = WRITER_STAGE["sequences"]


@dataclass(frozen=True)
class SequencesRootAttrs:
    """Root attributes: the recordings that sample ``recording`` indices point into, and the split names that
    sample ``split`` indices point into."""

    recordings: list[str]
    splits: list[str]

    def to_attrs(self) -> dict[str, Any]:
        return {"recordings": self.recordings, "splits": self.splits}

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any], where: str) -> SequencesRootAttrs:
        r = AttrReader(attrs, where, _STAGE)
        recordings, splits = r.strings("recordings"), r.strings("splits")
        assert recordings is not None and splits is not None
        return cls(recordings, splits)


@dataclass(frozen=True)
class SpacingAttrs:
    """Attributes of a ``sequences.zarr/<spacing>`` group: the largest gap, the seed, the sample length N, the
    draws per labelled frame and the start policy (clamp | drop)."""

    delta_max: int
    seed: int
    length: int
    variants: int | None = None
    start_policy: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    _KNOWN = ("delta_max", "seed", "length", "variants", "start_policy")

    def to_attrs(self) -> dict[str, Any]:
        out: dict[str, Any] = {"delta_max": self.delta_max, "seed": self.seed, "length": self.length}
        put(out, "variants", self.variants)
        put(out, "start_policy", self.start_policy)
        return {**out, **self.extra}

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any], where: str) -> SpacingAttrs:
        r = AttrReader(attrs, where, _STAGE)
        delta_max, seed, length = r.integer("delta_max"), r.integer("seed"), r.integer("length")
        assert delta_max is not None and seed is not None and length is not None
        return cls(
            delta_max=delta_max,
            seed=seed,
            length=length,
            variants=r.integer("variants", required=False),
            start_policy=r.string("start_policy", required=False),
            extra=extra_attrs(attrs, cls._KNOWN),
        )


@dataclass(frozen=True)
class SpacingSamples:
    """The per-sample arrays of one spacing group, field for field (the spec's names): what
    :class:`SequencesWriter` writes and :class:`SpacingGroup` reads lazily."""

    recording: NDArray[np.int32]  # index into the root's recordings
    frames: NDArray[np.int32]  # [sample, N] frame indices, oldest first
    split: NDArray[np.uint8]  # index into the root's splits
    variant: NDArray[np.int32]  # which draw of its labelled frame
    clamped: NDArray[np.uint8]  # frames clamped at the recording's start

    def __len__(self) -> int:
        return len(self.recording)


class SequencesWriter:
    """Writes ``sequences.zarr`` spacing groups, the mirror of :class:`SpacingGroup`: typed values in, no array name
    spelled by the stage."""

    def __init__(self, writer: StoreWriter) -> None:
        if writer.spec.kind != "sequences":
            raise StoreError(f"a SequencesWriter writes sequences stores, not {writer.spec.kind}")  # a croptrail bug
        self.writer = writer

    def spacing(self, name: str, attrs: SpacingAttrs, samples: SpacingSamples) -> None:
        group = self.writer.group(name, attrs=attrs)
        for item in fields(SpacingSamples):
            self.writer.write_array(group, item.name, getattr(samples, item.name))


class SpacingGroup(GroupView):
    """One spacing mode: its attributes and the per-sample arrays (lazy zarr arrays)."""

    @cached_property
    def attrs(self) -> SpacingAttrs:
        return SpacingAttrs.from_attrs(self.group.attrs.asdict(), self.where)

    @property
    def samples(self) -> int:
        return int(self.recording.shape[0])

    @property
    def recording(self) -> ZArray:
        return self.array("recording")

    @property
    def frames(self) -> ZArray:
        return self.array("frames")

    @property
    def split(self) -> ZArray:
        return self.array("split")

    @property
    def variant(self) -> ZArray:
        return self.array("variant")

    @property
    def clamped(self) -> ZArray | None:
        return self.optional("clamped")


class SequencesStore(StoreView[SpacingGroup]):
    """A validated ``sequences.zarr``: root attributes and one group per spacing mode."""

    KIND = "sequences"
    VIEW = SpacingGroup

    def __init__(self, store: Store):
        super().__init__(store)
        self.root_attrs = SequencesRootAttrs.from_attrs(store.root.attrs.asdict(), store.path)

    @property
    def recordings(self) -> list[str]:
        """The recording names that sample ``recording`` indices point into."""
        return list(self.root_attrs.recordings)

    @property
    def splits(self) -> list[str]:
        return list(self.root_attrs.splits)

    @property
    def spacings(self) -> list[str]:
        return self.names

    def split_index(self, split: str) -> int:
        """The code of ``split`` in the ``split`` arrays; a StoreError names the splits there are."""
        if split not in self.root_attrs.splits:
            raise StoreError(f"{self.path} has no split {split!r}; it has {self.splits}.")
        return self.root_attrs.splits.index(split)

    def spacing(self, name: str) -> SpacingGroup:
        return self.view(name)

    def targets(self, spacing: str, split: str) -> list[tuple[str, int]]:
        """(recording, labelled frame) of every sample of ``split`` in the ``spacing`` group, in sample order: the
        images a model trained or scored on that split predicts (a StoreError names the splits there are)."""
        code = self.split_index(split)
        group = self.spacing(spacing)
        index = np.flatnonzero(read(group.split) == code)
        frames, recording = read(group.frames), read(group.recording)
        return [(self.recordings[int(recording[i])], int(frames[i, -1])) for i in index]
