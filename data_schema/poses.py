"""Typed access to ``poses.zarr``: per recording the trajectories of every pose source and the pair quality.

``croptrail refine`` writes each recording's group attributes as a :class:`PosesAttrs`; readers open the
store with :meth:`PosesStore.open` and get a :class:`PosesRecording` with the parsed attributes and
lazy arrays. The pose sources are :data:`data_schema.spec.POSE_SOURCES`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from data_schema.attrs import AttrReader, Matrix, extra_attrs, put
from data_schema.errors import StoreError
from data_schema.spec import POSE_SOURCES, WRITER_STAGE, spec_for
from data_schema.store import StoreWriter, ZArray, read
from data_schema.views import GroupView, StoreView

_STAGE = WRITER_STAGE["poses"]


@dataclass(frozen=True)
class FusionInfo:
    """How the refined trajectory was fused: the method, whether it converged, its message, the wheel noise used."""

    method: str
    converged: bool
    message: str
    wheel_noise: str

    def to_attrs(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "converged": self.converged,
            "message": self.message,
            "wheel_noise": self.wheel_noise,
        }


@dataclass(frozen=True)
class KissIcpInfo:
    """The kiss-icp cross-check's outcome: its status (ok | aborted | ...), message, frames done, and the tracking
    verdict (``tracking``, ``reason`` and the medians it was judged by), stored flat after the first three."""

    status: str
    message: str
    frames: int
    tracking: dict[str, Any] = field(default_factory=dict)

    def to_attrs(self) -> dict[str, Any]:
        return {"status": self.status, "message": self.message, "frames": self.frames, **self.tracking}

    @classmethod
    def from_mapping(cls, value: Mapping[str, Any], r: AttrReader) -> KissIcpInfo:
        try:
            status, message, frames = str(value["status"]), str(value["message"]), int(value["frames"])
        except (KeyError, TypeError, ValueError) as exc:
            raise r.fail("kiss_icp", f"lacks a readable status, message or frames ({exc})") from None
        return cls(
            status, message, frames, {k: v for k, v in value.items() if k not in ("status", "message", "frames")}
        )


@dataclass(frozen=True)
class PosesAttrs:
    """The attributes of a ``poses.zarr/<recording>`` group, in the order refine stores them.

    Only ``T_base_camera`` is required by the contract; the others are what refine records about its run
    (None when a store written by another tool lacks them). ``kiss_icp`` is the cross-check's outcome
    (status, message, frames and its tracking verdict), stored as null when it did not run
    (``kiss_icp=None`` with ``records_kiss_icp=True``, refine's case).
    """

    T_base_camera: Matrix
    K: Matrix | None = None
    method: str | None = None
    polish: bool | None = None
    prior: str | None = None
    delta_max: int | None = None
    status_names: list[str] | None = None
    flag_names: dict[str, str] | None = None
    kiss_icp: KissIcpInfo | None = None
    records_kiss_icp: bool = True
    reference: str | None = None
    warnings: list[str] | None = None
    fusion: FusionInfo | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    _KNOWN = (
        "T_base_camera",
        "K",
        "method",
        "polish",
        "prior",
        "delta_max",
        "status_names",
        "flag_names",
        "kiss_icp",
        "reference",
        "warnings",
        "fusion",
    )

    def to_attrs(self) -> dict[str, Any]:
        out: dict[str, Any] = {"T_base_camera": self.T_base_camera}
        put(out, "K", self.K)
        put(out, "method", self.method)
        put(out, "polish", self.polish)
        put(out, "prior", self.prior)
        put(out, "delta_max", self.delta_max)
        put(out, "status_names", self.status_names)
        put(out, "flag_names", self.flag_names)
        if self.records_kiss_icp:
            out["kiss_icp"] = None if self.kiss_icp is None else self.kiss_icp.to_attrs()
        put(out, "reference", self.reference)
        put(out, "warnings", self.warnings)
        put(out, "fusion", None if self.fusion is None else self.fusion.to_attrs())
        return {**out, **self.extra}

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any], where: str) -> PosesAttrs:
        r = AttrReader(attrs, where, _STAGE)
        T = r.matrix("T_base_camera", 4, 4)
        assert T is not None
        fusion = r.mapping("fusion", required=False)
        flag_names = r.mapping("flag_names", required=False)
        kiss_icp = r.mapping("kiss_icp", required=False)
        return cls(
            T_base_camera=T,
            K=r.matrix("K", 3, 3, required=False),
            method=r.string("method", required=False),
            polish=r.boolean("polish", required=False),
            prior=r.string("prior", required=False),
            delta_max=r.integer("delta_max", required=False),
            status_names=r.strings("status_names", required=False),
            flag_names=None if flag_names is None else {str(k): str(v) for k, v in flag_names.items()},
            kiss_icp=None if kiss_icp is None else KissIcpInfo.from_mapping(kiss_icp, r),
            records_kiss_icp=r.has("kiss_icp"),
            reference=r.string("reference", required=False),
            warnings=r.strings("warnings", required=False),
            fusion=None if fusion is None else _fusion(fusion, r),
            extra=extra_attrs(attrs, cls._KNOWN),
        )


def _fusion(value: Mapping[str, Any], r: AttrReader) -> FusionInfo:
    try:
        return FusionInfo(
            str(value["method"]), bool(value["converged"]), str(value["message"]), str(value["wheel_noise"])
        )
    except KeyError as exc:
        raise r.fail("fusion", f"lacks {exc.args[0]!r}") from None


@dataclass(frozen=True)
class PairQuality:
    """A recording's ``pair/*`` arrays, field for field (the names are the spec's, after ``pair/``): every frame pair
    refine estimated, and how its estimate fared. :class:`PosesWriter` writes it, :meth:`PosesRecording.pairs` reads
    it back; the descriptions and units are the spec's (``data_schema/spec.py``)."""

    source: NDArray[np.int32]
    target: NDArray[np.int32]
    fitness: NDArray[np.float32]
    rmse: NDArray[np.float32]
    status: NDArray[np.uint8]
    flags: NDArray[np.uint8]
    motion: NDArray[np.float64]
    prior: NDArray[np.float64]
    photometric: NDArray[np.float32]
    cost: NDArray[np.float32]
    prior_cost: NDArray[np.float32]
    prior_deviation: NDArray[np.float32]
    prior_deviation_deg: NDArray[np.float32]
    prior_mahalanobis: NDArray[np.float32]
    sigma_translation: NDArray[np.float32]
    sigma_rotation_deg: NDArray[np.float32]
    weight: NDArray[np.float32]

    @property
    def edges(self) -> NDArray[np.int32]:
        """``[pair, 2]`` (i, j) frame indices."""
        return np.stack([self.source, self.target], axis=1).astype(np.int32, copy=False)

    def __len__(self) -> int:
        return len(self.source)


class PosesRecording(GroupView):
    """One recording of a poses store: attributes, trajectories per pose source and per-pair arrays (lazy)."""

    @cached_property
    def attrs(self) -> PosesAttrs:
        return PosesAttrs.from_attrs(self.group.attrs.asdict(), self.where)

    @property
    def T_base_camera(self) -> NDArray[np.float64]:
        return np.asarray(self.attrs.T_base_camera, dtype=np.float64)

    @property
    def sources(self) -> list[str]:
        """The pose sources this recording holds, in :data:`POSE_SOURCES` order."""
        return [s for s in POSE_SOURCES if s in self.group]

    @property
    def stamp_ns(self) -> ZArray:
        return self.array("stamp_ns")

    def trajectory(self, source: str) -> ZArray:
        """The ``[frame, 4, 4]`` T_odom_base of one pose source (see :attr:`sources` for those present)."""
        return self.array(source)

    def pairs(self) -> PairQuality:
        """The ``pair/*`` arrays, read whole; an optional array a store written by another tool lacks comes back
        filled (NaN, or 0 for ``flags``) at the length of ``pair/source``."""
        count = int(self.array("pair/source").shape[0])
        values: dict[str, Any] = {}
        for item in fields(PairQuality):
            path = f"pair/{item.name}"
            if self.has(path):
                values[item.name] = read(self.array(path))
            else:
                spec = spec_for("poses").array(path)
                shape = (count, *(4 for _ in spec.dims[1:]))
                values[item.name] = np.full(shape, 0 if spec.dtype == "uint8" else np.nan, dtype=spec.dtype)
        return PairQuality(**values)


class PosesStore(StoreView[PosesRecording]):
    """A validated ``poses.zarr``: recordings by name."""

    KIND = "poses"
    VIEW = PosesRecording

    def recording(self, name: str) -> PosesRecording:
        return self.view(name)


class PosesWriter:
    """Writes ``poses.zarr`` recording groups, the mirror of :class:`PosesRecording`: a stage hands over typed values
    (:class:`PosesAttrs`, trajectories by pose source, :class:`PairQuality`) and spells no array name."""

    def __init__(self, writer: StoreWriter) -> None:
        if writer.spec.kind != "poses":
            raise StoreError(f"a PosesWriter writes poses stores, not {writer.spec.kind}")  # a croptrail bug
        self.writer = writer

    def recording(
        self,
        name: str,
        attrs: PosesAttrs,
        stamp_ns: NDArray[np.int64],
        trajectories: Mapping[str, NDArray[np.float64]],
        pairs: PairQuality,
    ) -> None:
        unknown = [s for s in trajectories if s not in POSE_SOURCES]
        if unknown:
            raise StoreError(f"{name}: unknown pose source(s) {unknown}; poses.zarr holds {', '.join(POSE_SOURCES)}")
        group = self.writer.group(name, attrs=attrs)
        self.writer.write_array(group, "stamp_ns", stamp_ns)
        for source, poses in trajectories.items():
            self.writer.write_array(group, source, poses)
        for item in fields(PairQuality):
            self.writer.write_array(group, f"pair/{item.name}", getattr(pairs, item.name))
