"""Typed access to ``raw.zarr``: one :class:`RawRecording` per group, with its attrs model and its camera.

``croptrail extract`` writes each recording's group attributes as a :class:`RawAttrs` (``writer.group(name,
attrs=RawAttrs(...))``); every reader opens the store with :meth:`RawStore.open` and gets a
:class:`RawRecording`: the parsed attributes, one :class:`~data_schema.camera.Camera`, and the arrays,
lazily (zarr arrays: slicing reads only the chunks asked for). The native-rate streams are in
:attr:`RawRecording.streams`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from data_schema.attrs import AttrReader, Matrix, extra_attrs, put
from data_schema.camera import Camera
from data_schema.errors import StoreError
from data_schema.spec import UNLABELED, WRITER_STAGE
from data_schema.store import StoreWriter, ZArray
from data_schema.views import GroupView, StoreView

_STAGE = WRITER_STAGE["raw"]

#: Bits of the raw store's ``affected`` array (and of the simulator's ``/ground_truth/affected`` images): which
#: nuisance changed a pixel away from what its label shows.
AFFECTED_BITS: dict[str, int] = {"shadow": 1, "robot": 2, "blur": 4, "exposure": 8, "glare": 16}


@dataclass(frozen=True)
class RawAttrs:
    """The attributes of a ``raw.zarr/<recording>`` group, in the order they are stored.

    ``T_base_imu`` is None when the IMU has no extrinsics; bag extracts always record the key (as null then),
    the published folder layout, which has no IMU, records none (``records_T_base_imu=False``).
    ``image_sets`` is the published layout's own split of the labelled frames, ``published`` the statistics of
    its yaml as the authors computed them (``weights``: their class weights mapped onto ``class_names``,
    ``img_mu``/``img_std``, ``super_categories``, ...). Attributes this model does not
    name are kept in ``extra`` and written after the named ones.
    """

    K: Matrix
    distortion: list[float]
    image_size: list[int]
    T_base_camera: Matrix
    class_names: list[str]
    frame_ids: dict[str, Any]
    topics: dict[str, Any]
    T_base_imu: Matrix | None = None
    records_T_base_imu: bool = True
    image_sets: dict[str, list[int]] | None = None
    depth_units: str | None = None
    source: dict[str, Any] | None = None
    summary: dict[str, Any] | None = None
    published: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    _KNOWN = (
        "K",
        "distortion",
        "image_size",
        "T_base_camera",
        "T_base_imu",
        "class_names",
        "frame_ids",
        "topics",
        "image_sets",
        "depth_units",
        "source",
        "summary",
        "published",
    )

    @property
    def width(self) -> int:
        return int(self.image_size[0])

    @property
    def height(self) -> int:
        return int(self.image_size[1])

    def to_attrs(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "K": self.K,
            "distortion": self.distortion,
            "image_size": self.image_size,
            "T_base_camera": self.T_base_camera,
        }
        if self.records_T_base_imu:
            out["T_base_imu"] = self.T_base_imu
        out["class_names"] = self.class_names
        out["frame_ids"] = self.frame_ids
        out["topics"] = self.topics
        put(out, "image_sets", self.image_sets)
        put(out, "depth_units", self.depth_units)
        put(out, "source", self.source)
        put(out, "summary", self.summary)
        put(out, "published", self.published)
        return {**out, **self.extra}

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any], where: str) -> RawAttrs:
        """Parse a group's attributes; a missing or mistyped one raises a StoreError naming ``where``."""
        r = AttrReader(attrs, where, _STAGE)
        image_sets = r.mapping("image_sets", required=False)
        return cls(
            K=_required(r.matrix("K", 3, 3)),
            distortion=_required(r.numbers("distortion")),
            image_size=_required(r.integers("image_size", length=2)),
            T_base_camera=_required(r.matrix("T_base_camera", 4, 4)),
            class_names=_required(r.strings("class_names")),
            frame_ids=_required(r.mapping("frame_ids")),
            topics=_required(r.mapping("topics")),
            T_base_imu=r.matrix("T_base_imu", 4, 4, required=False),
            records_T_base_imu=r.has("T_base_imu"),
            image_sets=None if image_sets is None else {str(k): list(v) for k, v in image_sets.items()},
            depth_units=r.string("depth_units", required=False),
            source=r.mapping("source", required=False),
            summary=r.mapping("summary", required=False),
            published=r.mapping("published", required=False),
            extra=extra_attrs(attrs, cls._KNOWN),
        )


#: The presets a store's setup can name (the simulator's, standing for SB20 and BUP20).
PRESETS = ("field", "glasshouse")


@dataclass(frozen=True)
class RawRootAttrs:
    """The root attribute ``setup`` of ``raw.zarr``: which data set kind the store is (``preset``: field = SB20-like,
    glasshouse = BUP20-like, or None) and how extract knew it (``source``: ``--preset``, ``simulator manifest``,
    ``class list`` or ``none``). The later stages take their fusion levels, metric and report folder from it, so
    data given by paths is trained and scored as what it is. Stores written before it existed have none."""

    preset: str | None
    source: str

    def to_attrs(self) -> dict[str, Any]:
        return {"setup": {"preset": self.preset, "source": self.source}}

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any], where: str) -> RawRootAttrs:
        setup = attrs.get("setup")
        if not isinstance(setup, Mapping):
            return cls(None, "not recorded (a store from an older extract)")
        preset = setup.get("preset")
        return cls(str(preset) if preset in PRESETS else None, str(setup.get("source") or "none"))


def _required(value: Any) -> Any:
    assert value is not None  # AttrReader raised for a missing required attribute
    return value


@dataclass(frozen=True)
class WheelStream:
    """Native-rate wheel odometry: stamps, T_odom_base, and (when recorded) the body twist and its covariance."""

    stamp_ns: ZArray
    pose: ZArray
    twist: ZArray | None
    twist_covariance: ZArray | None


@dataclass(frozen=True)
class ImuStream:
    """Native-rate IMU: stamps, gyro (rad/s) and accelerometer (m/s^2), in the IMU frame."""

    stamp_ns: ZArray
    angular_velocity: ZArray
    linear_acceleration: ZArray | None


@dataclass(frozen=True)
class Streams:
    wheel: WheelStream
    #: None when the recording has no IMU stream (stamps and gyro)
    imu: ImuStream | None


class RawRecording(GroupView):
    """One recording of a raw store: parsed attributes, its camera, and its arrays (lazy zarr arrays)."""

    @cached_property
    def attrs(self) -> RawAttrs:
        return RawAttrs.from_attrs(self.group.attrs.asdict(), self.where)

    @cached_property
    def camera(self) -> Camera:
        """The recording's camera (K, image size, distortion, T_base_camera) from its attributes."""
        a = self.attrs
        return Camera(
            K=np.asarray(a.K, dtype=np.float64),
            width=a.width,
            height=a.height,
            T_base_camera=np.asarray(a.T_base_camera, dtype=np.float64),
            distortion=np.asarray(a.distortion, dtype=np.float64),
        )

    @property
    def frames(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def stamp_ns(self) -> ZArray:
        return self.array("stamp_ns")

    @property
    def rgb(self) -> ZArray:
        return self.array("rgb")

    @property
    def depth(self) -> ZArray:
        return self.array("depth")

    @property
    def label(self) -> ZArray:
        return self.array("label")

    @property
    def labeled(self) -> ZArray:
        return self.array("labeled")

    @property
    def wheel_pose(self) -> ZArray:
        return self.array("wheel_pose")

    @property
    def gt_pose(self) -> ZArray | None:
        return self.optional("gt_pose")

    @property
    def rgbd_odom_pose(self) -> ZArray | None:
        return self.optional("rgbd_odom_pose")

    @property
    def robot_mask(self) -> ZArray | None:
        return self.optional("robot_mask")

    @property
    def affected(self) -> ZArray | None:
        """Per-pixel nuisance flags (:data:`AFFECTED_BITS`), when the source's ground truth has them."""
        return self.optional("affected")

    @property
    def streams(self) -> Streams:
        wheel = WheelStream(
            self.array("wheel/stamp_ns"),
            self.array("wheel/pose"),
            self.optional("wheel/twist"),
            self.optional("wheel/twist_covariance"),
        )
        imu = None
        if self.has("imu/stamp_ns") and self.has("imu/angular_velocity"):
            imu = ImuStream(
                self.array("imu/stamp_ns"),
                self.array("imu/angular_velocity"),
                self.optional("imu/linear_acceleration"),
            )
        return Streams(wheel, imu)


@dataclass(frozen=True)
class FrameArrays:
    """A raw recording's per-frame image arrays, laid out empty by :meth:`RawRecordingWriter.frame_arrays` and
    filled shard by shard (``affected`` only where the source has nuisance ground truth)."""

    rgb: ZArray
    depth: ZArray
    label: ZArray
    affected: ZArray | None


class RawRecordingWriter:
    """Writes one ``raw.zarr/<recording>`` group, the mirror of :class:`RawRecording`: the stage hands over typed
    values and spells no array name. Worker processes :meth:`attach` to the store being written, one recording each;
    :meth:`finish` writes the group's attributes last."""

    def __init__(self, writer: StoreWriter, name: str) -> None:
        if writer.spec.kind != "raw":
            raise StoreError(f"a RawRecordingWriter writes raw stores, not {writer.spec.kind}")  # a croptrail bug
        self.writer, self.name = writer, name
        self.group = writer.group(name)

    @classmethod
    def attach(cls, store_path: str, name: str) -> RawRecordingWriter:
        return cls(StoreWriter.attach(store_path, "raw"), name)

    def frame_arrays(self, frames: int, height: int, width: int, *, affected: bool = False) -> FrameArrays:
        """Empty ``rgb``, ``depth``, ``label`` (all unlabelled) and, with ``affected``, ``affected`` (all clean)."""
        w = self.writer
        return FrameArrays(
            rgb=w.create_array(self.group, "rgb", (frames, height, width, 3)),
            depth=w.create_array(self.group, "depth", (frames, height, width)),
            label=w.create_array(self.group, "label", (frames, height, width), fill_value=UNLABELED),
            affected=w.create_array(self.group, "affected", (frames, height, width), fill_value=0)
            if affected
            else None,
        )

    def frame_table(
        self, stamp_ns: NDArray[np.int64], labeled: NDArray[np.bool_], wheel_pose: NDArray[np.float64]
    ) -> None:
        """Per frame: its stamp, whether it is labelled, and the wheel odometry interpolated to it."""
        self.writer.write_array(self.group, "labeled", labeled)
        self.writer.write_array(self.group, "stamp_ns", stamp_ns)
        self.writer.write_array(self.group, "wheel_pose", wheel_pose)

    def wheel(
        self,
        stamp_ns: NDArray[np.int64],
        pose: NDArray[np.float64],
        twist: NDArray[np.float64] | None = None,
        twist_covariance: NDArray[np.float64] | None = None,
    ) -> None:
        """The native-rate wheel odometry (:class:`WheelStream` reads it back)."""
        self.writer.write_array(self.group, "wheel/stamp_ns", stamp_ns)
        self.writer.write_array(self.group, "wheel/pose", pose)
        if twist is not None:
            self.writer.write_array(self.group, "wheel/twist", twist)
        if twist_covariance is not None:
            self.writer.write_array(self.group, "wheel/twist_covariance", twist_covariance)

    def imu(
        self,
        stamp_ns: NDArray[np.int64],
        angular_velocity: NDArray[np.float64],
        linear_acceleration: NDArray[np.float64] | None = None,
    ) -> None:
        """The native-rate IMU (:class:`ImuStream` reads it back)."""
        self.writer.write_array(self.group, "imu/stamp_ns", stamp_ns)
        self.writer.write_array(self.group, "imu/angular_velocity", angular_velocity)
        if linear_acceleration is not None:
            self.writer.write_array(self.group, "imu/linear_acceleration", linear_acceleration)

    def robot_mask(self, mask: NDArray[np.bool_]) -> None:
        self.writer.write_array(self.group, "robot_mask", mask)

    def gt_pose(self, poses: NDArray[np.float64]) -> None:
        self.writer.write_array(self.group, "gt_pose", poses)

    def rgbd_odom_pose(self, poses: NDArray[np.float64]) -> None:
        self.writer.write_array(self.group, "rgbd_odom_pose", poses)

    def finish(self, attrs: RawAttrs) -> None:
        """The group's attributes, once its arrays are written."""
        self.writer.group(self.name, attrs=attrs)


class RawStore(StoreView[RawRecording]):
    """A validated ``raw.zarr``: recordings by name, in stored (sorted) order."""

    KIND = "raw"
    VIEW = RawRecording

    def recording(self, name: str) -> RawRecording:
        """The recording ``name``; a StoreError lists the ones there are when it is not in the store."""
        return self.view(name)

    def recordings(self) -> list[RawRecording]:
        return [self.view(name) for name in self.names]

    @property
    def setup(self) -> RawRootAttrs:
        """The data set kind the store records (its preset and how it was known)."""
        return RawRootAttrs.from_attrs(self.store.root.attrs.asdict(), self.path)

    @property
    def preset(self) -> str | None:
        return self.setup.preset
