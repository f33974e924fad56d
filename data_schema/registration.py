"""Encoding of the registration cache (``registration.zarr``) and a reader for it, in numpy.

``shift`` is int16 fixed point: stored value × ``scale_factor`` = pixels, ``SHIFT_INVALID`` (-32768) =
invalid. Why not float16: float16 keeps 11 significant bits, so shifts of 128–256 px are rounded to
0.125 px steps (errors up to 0.0625 px) and 256–512 px to 0.25 px. Fixed point spends the same two
bytes on a uniform step. The step is the smallest power of two for which every shift that stays
inside the image fits (``|Δ| < max(W, H) - 0.5``): 1/32 px at 640x480 (error <= 1/64 px), 1/64 px at
320x240. A power of two makes decoding exact in float32. ``scale_factor`` follows the CF convention,
so CF-aware readers decode it by themselves.

``target_depth`` is uint16 millimetres like ``raw/depth`` (0 = invalid or unknown): a uniform 0.5 mm
rounding error to 65 m, where float16 metres would round by up to 1 mm from 2 m and 2 mm from 4 m.

``croptrail register`` writes the attributes as models (:class:`RegistrationRootAttrs`,
:class:`RegistrationAttrs`, :func:`write_shift_encoding`); readers open the store with
:meth:`RegistrationStore.open` and check it against the samples with :func:`check_matches`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import zarr
from numpy.typing import NDArray

from data_schema.attrs import AttrReader, extra_attrs, put
from data_schema.errors import StoreError
from data_schema.sequences import SequencesStore, SpacingAttrs
from data_schema.spec import SHIFT_INVALID, WRITER_STAGE
from data_schema.store import Store, StoreWriter, ZArray, array_at, read
from data_schema.views import GroupView, StoreView

_STAGE = WRITER_STAGE["registration"]

_INT16_MAX = 32767
#: Finest fixed-point step used (1/256 px): finer buys nothing against float32 Δ computation noise.
FINEST_SCALE_LOG2 = 8


def shift_scale(width: int, height: int) -> float:
    """The fixed-point step (px per stored unit) for images of this size: a power of two."""
    largest = max(int(width), int(height)) - 0.5  # |Δ| of a valid pixel stays below this
    k = min(FINEST_SCALE_LOG2, math.floor(math.log2(_INT16_MAX / largest)))
    return 2.0**-k


def encode_shift(shift: NDArray[np.floating[Any]], scale: float) -> NDArray[np.int16]:
    """float (du, dv), NaN = invalid -> int16 fixed point (round half to even), SHIFT_INVALID = invalid."""
    s = np.asarray(shift, dtype=np.float64)
    valid = np.isfinite(s).all(axis=-1, keepdims=True)
    q = np.rint(np.where(valid, s, 0.0) / scale)
    if np.abs(q).max(initial=0) > _INT16_MAX:
        worst = float(np.abs(np.where(valid, s, 0.0)).max())
        raise StoreError(
            f"a shift of {worst:.1f} px does not fit the fixed-point range ±{_INT16_MAX * scale:.1f} px of this image "
            "size; a valid shift never leaves the image, so the shift matrix is wrong."
        )
    out = q.astype(np.int16)
    out[~np.broadcast_to(valid, out.shape)] = SHIFT_INVALID
    return out


def decode_shift(stored: NDArray[np.int16], scale: float) -> NDArray[np.float32]:
    """int16 fixed point -> float32 pixels, NaN where invalid (both components together)."""
    q = np.asarray(stored)
    out = q.astype(np.float32)
    out *= np.float32(scale)  # a power of two: exact
    out[(q[..., 0] == SHIFT_INVALID) | (q[..., 1] == SHIFT_INVALID)] = np.nan  # (4x faster than .any(axis=-1))
    return out


def encode_depth(depth_m: NDArray[np.floating[Any]]) -> NDArray[np.uint16]:
    """Metres (<= 0 or non-finite = unknown) -> uint16 millimetres, 0 = unknown, clipped at 65.535 m."""
    d = np.asarray(depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    mm = np.clip(np.rint(np.where(ok, d, 0.0) * 1000.0), 1, 65535)
    return np.where(ok, mm, 0).astype(np.uint16)


def decode_depth(stored: NDArray[np.uint16]) -> NDArray[np.float32]:
    """uint16 millimetres -> float32 metres (0 stays 0 = unknown)."""
    return np.asarray(stored).astype(np.float32) * np.float32(0.001)


# -------------------------------------------------------------------------------------------- attributes


@dataclass(frozen=True)
class RegistrationRootAttrs:
    """Root attributes: sequences.zarr's recording list, which sample ``recording`` indices point into."""

    recordings: list[str]
    #: True for the study's ablation store, whose every shift is 0 (Δ = identity); stored only when True.
    identity: bool = False

    def to_attrs(self) -> dict[str, Any]:
        out: dict[str, Any] = {"recordings": self.recordings}
        if self.identity:
            out["identity"] = True
        return out

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any], where: str) -> RegistrationRootAttrs:
        recordings = AttrReader(attrs, where, _STAGE).strings("recordings")
        assert recordings is not None
        return cls(recordings, identity=attrs.get("identity") is True)


@dataclass(frozen=True)
class RegistrationAttrs:
    """Attributes of a ``registration.zarr/<source>/<spacing>`` group, in stored order: the pose source, the
    spacing mode, the image size Δ was computed at, and the sampling attributes copied from sequences.zarr.
    Attributes this model does not name are kept in ``extra``; ``identity`` marks the study's ablation (every shift
    0) and is stored, last, only when True."""

    pose_source: str
    spacing: str
    image_size: list[int] | None = None
    delta_max: int | None = None
    seed: int | None = None
    length: int | None = None
    variants: int | None = None
    start_policy: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    identity: bool = False

    _KNOWN = (
        "pose_source",
        "spacing",
        "image_size",
        "delta_max",
        "seed",
        "length",
        "variants",
        "start_policy",
        "identity",
    )

    @classmethod
    def for_samples(
        cls, pose_source: str, spacing: str, image_size: tuple[int, int], samples: SpacingAttrs
    ) -> RegistrationAttrs:
        """The attributes of the registration of one spacing group's samples (its sampling attributes copied)."""
        return cls(
            pose_source=pose_source,
            spacing=spacing,
            image_size=[int(image_size[0]), int(image_size[1])],
            delta_max=samples.delta_max,
            seed=samples.seed,
            length=samples.length,
            variants=samples.variants,
            start_policy=samples.start_policy,
        )

    def to_attrs(self) -> dict[str, Any]:
        out: dict[str, Any] = {"pose_source": self.pose_source, "spacing": self.spacing}
        put(out, "image_size", self.image_size)
        put(out, "delta_max", self.delta_max)
        put(out, "seed", self.seed)
        put(out, "length", self.length)
        put(out, "variants", self.variants)
        put(out, "start_policy", self.start_policy)
        out.update(self.extra)
        if self.identity:
            out["identity"] = True
        return out

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any], where: str) -> RegistrationAttrs:
        r = AttrReader(attrs, where, _STAGE)
        source, spacing = r.string("pose_source"), r.string("spacing")
        assert source is not None and spacing is not None
        return cls(
            pose_source=source,
            spacing=spacing,
            image_size=r.integers("image_size", length=2, required=False),
            delta_max=r.integer("delta_max", required=False),
            seed=r.integer("seed", required=False),
            length=r.integer("length", required=False),
            variants=r.integer("variants", required=False),
            start_policy=r.string("start_policy", required=False),
            extra=extra_attrs(attrs, cls._KNOWN),
            identity=attrs.get("identity") is True,
        )


def write_shift_encoding(shift: ZArray, scale: float) -> None:
    """Record the fixed-point encoding on the ``shift`` array (CF ``scale_factor`` and ``missing_value``)."""
    shift.attrs.update({"scale_factor": float(scale), "missing_value": SHIFT_INVALID})


def shift_scale_of(shift: Any, where: str) -> float:
    """The ``scale_factor`` of a stored ``shift`` array; a StoreError when it is missing."""
    try:
        return float(shift.attrs["scale_factor"])
    except KeyError:
        raise StoreError(
            f"{where}: the shift array has no 'scale_factor' attribute; the registration store is damaged or from "
            f"another tool. Re-run `{_STAGE}`."
        ) from None


def read_pairs(group: Any, sample: int | slice) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Decoded ``(shift [..., pair, H, W, 2] px, target_depth [..., pair, H, W] m)`` of one sample (or a slice)
    of a ``registration.zarr/<source>/<spacing>`` group."""
    where = group.store_path if hasattr(group, "store_path") else group
    scale = shift_scale_of(group["shift"], str(where))
    return decode_shift(read(group["shift"], sample), scale), decode_depth(read(group["target_depth"], sample))


# ----------------------------------------------------------------------------------------------- reading


class RegistrationGroup(GroupView):
    """The registration of one pose source and spacing mode: attributes and lazy arrays."""

    @cached_property
    def attrs(self) -> RegistrationAttrs:
        return RegistrationAttrs.from_attrs(self.group.attrs.asdict(), self.where)

    @property
    def shift(self) -> ZArray:
        """The stored int16 fixed-point shifts; :meth:`read_pairs` decodes them."""
        return self.array("shift")

    @property
    def target_depth(self) -> ZArray:
        return self.array("target_depth")

    @property
    def valid_fraction(self) -> ZArray:
        return self.array("valid_fraction")

    @property
    def recording(self) -> ZArray:
        return self.array("recording")

    @property
    def frames(self) -> ZArray:
        return self.array("frames")

    @cached_property
    def scale(self) -> float:
        return shift_scale_of(self.shift, f"{self.where}/shift")

    def read_pairs(self, sample: int | slice) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Decoded (shift px with NaN = invalid, target depth m with 0 = invalid) of one sample or a slice."""
        return decode_shift(read(self.shift, sample), self.scale), decode_depth(read(self.target_depth, sample))


class RegistrationStore(StoreView[RegistrationGroup]):
    """A validated ``registration.zarr``: groups ``<source>/<spacing>`` (see :attr:`names`)."""

    KIND = "registration"
    VIEW = RegistrationGroup

    def __init__(self, store: Store):
        super().__init__(store)
        self.root_attrs = RegistrationRootAttrs.from_attrs(store.root.attrs.asdict(), store.path)

    @property
    def recordings(self) -> list[str]:
        return list(self.root_attrs.recordings)

    def has(self, source: str, spacing: str) -> bool:
        return f"{source}/{spacing}" in self.store.groups

    def group(self, source: str, spacing: str) -> RegistrationGroup:
        return self.view(f"{source}/{spacing}")


def check_matches(
    registration: RegistrationStore, sequences: SequencesStore, pose_source: str, spacing: str
) -> RegistrationGroup:
    """The registration of ``pose_source``/``spacing``, checked to belong to the samples of ``sequences``: the group
    exists, it lists the same recordings, and it holds the same samples (recordings and frames, sample for sample).
    Each mismatch raises a StoreError saying what to re-run."""
    name = f"{pose_source}/{spacing}"
    if not registration.has(pose_source, spacing):
        sources = sorted({g.split("/")[0] for g in registration.names if g.endswith(f"/{spacing}")})
        raise StoreError(
            f"{registration.path} has no registration for pose source {pose_source!r} and spacing {spacing!r}"
            + (
                f" (pose sources there for {spacing}: {', '.join(sources)})"
                if sources
                else f" (it holds {', '.join(sorted(registration.names))})"
            )
            + f". Choose one of those (--odometry), or re-run `croptrail register` with the source "
            f"{pose_source!r} in its sources (it needs that trajectory in poses.zarr)."
        )
    theirs, ours = registration.recordings, sequences.recordings
    if theirs and theirs != ours:
        raise StoreError(
            f"{registration.path} was computed for recordings {theirs}, but {sequences.path} lists {ours}: they come "
            "from different runs. Re-run `croptrail register` after `croptrail sequences`."
        )
    group = registration.group(pose_source, spacing)
    samples = sequences.spacing(spacing)
    if not np.array_equal(read(group.frames), read(samples.frames)) or not np.array_equal(
        read(group.recording), read(samples.recording)
    ):
        raise StoreError(
            f"{registration.path}/{name} was computed for other samples than {sequences.path}/{spacing}; "
            "re-run `croptrail register` after `croptrail sequences`."
        )
    return group


class RegistrationWriter:
    """Writes ``registration.zarr`` groups, the mirror of :class:`RegistrationGroup`: :meth:`lay_out` creates a group's
    empty ``shift`` and ``target_depth`` (metadata only), :meth:`write_shard` fills whole shards of them (from worker
    processes: :meth:`attach`), :meth:`finish` writes the per-sample arrays once every shard is in."""

    def __init__(self, writer: StoreWriter) -> None:
        if writer.spec.kind != "registration":
            raise StoreError(f"a RegistrationWriter writes registration stores, not {writer.spec.kind}")  # a bug
        self.writer = writer

    @classmethod
    def attach(cls, store_path: str) -> RegistrationWriter:
        """The writer of a store being written, reopened in a worker process."""
        return cls(StoreWriter.attach(store_path, "registration"))

    def lay_out(
        self,
        source: str,
        spacing: str,
        attrs: RegistrationAttrs,
        samples: int,
        pairs: int,
        size: tuple[int, int],
        scale: float,
        shard_samples: int,
    ) -> None:
        """The empty ``shift`` (int16 fixed point at ``scale``, invalid everywhere) and ``target_depth`` (0 mm) of
        ``samples`` samples of ``pairs`` pairs at ``size`` (width, height), ``shard_samples`` samples per shard."""
        width, height = size
        group = self.writer.group(f"{source}/{spacing}", attrs=attrs)
        shape = (samples, pairs, height, width)
        shift = self.writer.create_array(
            group, "shift", (*shape, 2), shard_frames=shard_samples, fill_value=SHIFT_INVALID
        )
        write_shift_encoding(shift, scale)
        self.writer.create_array(group, "target_depth", shape, shard_frames=shard_samples, fill_value=0)

    def write_shard(
        self, source: str, spacing: str, lo: int, shift: NDArray[np.int16], target_depth: NDArray[np.uint16]
    ) -> None:
        """Samples ``lo .. lo + len(shift)`` of a laid-out group, already encoded (:func:`encode_shift`,
        :func:`encode_depth`)."""
        prefix = f"{source}/{spacing}"
        array_at(self.writer.root, f"{prefix}/shift")[lo : lo + len(shift)] = shift
        array_at(self.writer.root, f"{prefix}/target_depth")[lo : lo + len(target_depth)] = target_depth

    def finish(
        self,
        source: str,
        spacing: str,
        valid_fraction: NDArray[np.float32],
        recording: NDArray[np.int32],
        frames: NDArray[np.int32],
    ) -> None:
        """The per-sample arrays of a laid-out group: share of valid pixels per pair, and which sample it is."""
        group = self.writer.root[f"{source}/{spacing}"]
        if not isinstance(group, zarr.Group):
            raise StoreError(f"{source}/{spacing} was not laid out before its samples were written")  # a bug
        self.writer.write_array(group, "valid_fraction", valid_fraction)
        self.writer.write_array(group, "recording", recording)
        self.writer.write_array(group, "frames", frames)
