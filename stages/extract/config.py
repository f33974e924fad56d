"""Parameters of ``croptrail extract``: where the bags are, which topics play which role, how to sync."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from stages.options import option

#: Class names of the simulator's presets, and the paper's classes of the published data sets they stand for
#: (field: SB20 as background, crop, weed; glasshouse: BUP20 as background and sweet pepper).
PRESET_CLASSES = {"field": ["background", "crop", "weed"], "glasshouse": ["background", "fruit"]}

ROLES = (
    "color",
    "depth",
    "camera_info",
    "odom",
    "imu",
    "labels",
    "ground_truth",
    "tf",
    "tf_static",
    "affected",
    "robot_mask",
)


class TopicOverrides(BaseModel):
    """Topic per role; ``None`` lets discovery choose by message type and name."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    color: str | None = None
    depth: str | None = None
    camera_info: str | None = None
    odom: str | None = None
    imu: str | None = None
    labels: str | None = None
    ground_truth: str | None = None
    affected: str | None = None  # per-pixel nuisance flags (mono8 bits, data_schema.raw.AFFECTED_BITS)
    robot_mask: str | None = None  # robot parts in view (mono8, non-zero = robot; the first message is used)


class ExtractConfig(BaseModel):
    """``croptrail extract``: robot bags -> raw.zarr."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    inputs: list[str] = Field(
        [],
        description="bag files, ROS2 bag folders, .mcap files, folders of those, globs (none: the preset's "
        "data/bags/<preset>)",
    )
    preset: Literal["field", "glasshouse"] | None = option(
        None,
        "the built-in data set, field or glasshouse: reads data/bags/<preset> if no bag is given, writes "
        "data/<preset>/raw.zarr if no --out",
        metavar="PRESET",
        show_default="none: the bags given",
    )
    out: str | None = option(
        None, "output raw.zarr store (default data/<preset>/raw.zarr)", metavar="PATH", store="write"
    )
    topics: TopicOverrides = TopicOverrides()
    stamps: Literal["header", "receive"] = option(
        "header",
        "which time stamps to synchronise on: header (the messages' header stamps) or receive (the bag's receive "
        "times)",
    )
    sync_tolerance_ms: float | None = Field(
        None, gt=0, description="color/depth match window (default: half a frame period)"
    )
    odom_gap_s: float = Field(
        0.25, gt=0, description="frames inside a longer odometry gap are dropped, not interpolated"
    )
    depth_scale: float | None = option(None, "16-bit depth units per metre (default 1000 = mm; TUM: 5000)", gt=0)
    base_frame: str = Field("base_link", description="robot body frame of the odometry and extrinsics")
    T_base_camera: list[list[float]] | None = Field(None, description="4x4 extrinsics; overrides /tf_static")
    K: list[list[float]] | None = Field(None, description="3x3 intrinsics; used only when the bag has no CameraInfo")
    class_names: list[str] | None = Field(
        None, description="label class names (default: from the simulator's manifest)"
    )
    unknown: Literal["ignore", "background"] = option(
        "ignore",
        "published data sets: pixels of the 'unknown' super category (SB20) become ignore (255, "
        "neither trained nor scored) or background (as the authors' code paints them)",
    )
    skip_incomplete: bool = option(
        False,
        "published data sets: go on without image folders that lack depth/ or params.yaml and without "
        "COCO images that match no file (each reported); without it they are an error",
    )
    gt_tum: str | None = Field(None, description="ground-truth trajectory (TUM format) when the bag has none")

    @field_validator("T_base_camera")
    @classmethod
    def _pose_shape(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is not None and (len(value) != 4 or any(len(row) != 4 for row in value)):
            raise ValueError("T_base_camera must be a 4x4 matrix (list of 4 rows of 4 numbers)")
        return value

    @field_validator("K")
    @classmethod
    def _k_shape(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is not None and (len(value) != 3 or any(len(row) != 3 for row in value)):
            raise ValueError("K must be a 3x3 matrix (list of 3 rows of 3 numbers)")
        return value
