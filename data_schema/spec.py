"""The data contract: which arrays each store kind holds, with dimension names, dtypes and units.

The specs are plain data so that validation, creation and description all read the same table, and
so that the README's store tables can be checked against them by a test.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: Version of each store layout. Bump it when a layout changes incompatibly; readers refuse others.
#: raw and poses 2: the 4x4 pose dims were renamed ("4", "4") -> ("pose_row", "pose_col").
#: poses 3: the factor graph: per-pair covariance sigmas, Mahalanobis distance from the prior, robust weight.
SCHEMA_VERSIONS: dict[str, int] = {"raw": 2, "poses": 3, "sequences": 1, "registration": 1, "predictions": 1}

#: Stage that writes each kind, named in errors so the user knows what to re-run.
WRITER_STAGE: dict[str, str] = {
    "raw": "croptrail extract",
    "poses": "croptrail refine",
    "sequences": "croptrail sequences",
    "registration": "croptrail register",
    "predictions": "croptrail predict",
}

#: Dimensions that are image axes: arrays with both are chunked one frame per chunk and sharded.
IMAGE_DIMS = ("y", "x")

#: Label value of a pixel that carries no annotation.
UNLABELED = 255

#: Pose sources of poses.zarr (one ``[frame, 4, 4]`` trajectory each), in the order stages process them:
#: wheel odometry, the refined trajectory, the kiss-icp cross-check, ground truth.
POSE_SOURCES: tuple[str, ...] = ("wheel", "refined", "kiss_icp", "rgbd_odom", "gt")

#: ``poses.zarr`` ``pair/status`` codes (index = code); the group attr ``status_names`` spells them out.
STATUS_NAMES: tuple[str, ...] = (
    "refined",
    "fallback_quality",
    "fallback_jump",
    "fallback_input",
    "fallback_failed",
    "pruned",
)

#: ``poses.zarr`` ``pair/flags`` bits; the group attr ``flag_names`` spells them out.
FLAG_NAMES: dict[int, str] = {1: "imu_disagrees", 2: "kiss_icp_disagrees", 4: "no_wheel_prior", 8: "geometric_retry"}


@dataclass(frozen=True)
class ArraySpec:
    """One array of a group: its path inside the group, dims, dtype, units and whether it must exist.

    A dimension given as a digit string (``"3"``) or listed in ``FIXED_DIMS`` has that fixed size; any other name
    is a free size that must agree across every array of the group that uses it.
    """

    path: str
    dims: tuple[str, ...]
    dtype: str
    units: str | None = None
    required: bool = True
    description: str = ""
    #: zstd level: 3 by default; 1 for camera RGB, whose sensor noise compresses only ~1.16x at any
    #: level, so the cheaper level halves write time for the same size.
    zstd_level: int = 3

    @property
    def is_image(self) -> bool:
        return all(d in self.dims for d in IMAGE_DIMS)


@dataclass(frozen=True)
class StoreSpec:
    """A store kind: the group levels below the root and the arrays and attrs of each leaf group."""

    kind: str
    #: Names of the group levels from the root to a leaf, e.g. ``("recording",)``.
    levels: tuple[str, ...]
    arrays: tuple[ArraySpec, ...]
    group_attrs: tuple[str, ...] = ()
    root_attrs: tuple[str, ...] = ()
    description: str = ""
    extra: dict[str, str] = field(default_factory=dict)

    @property
    def version(self) -> int:
        return SCHEMA_VERSIONS[self.kind]

    def array(self, path: str) -> ArraySpec:
        for spec in self.arrays:
            if spec.path == path:
                return spec
        known = ", ".join(a.path for a in self.arrays)
        raise KeyError(f"store kind {self.kind!r} defines no array {path!r} (it has: {known})")


#: The key of the attribute that holds a croptrail store's (or group's) typed attributes.
ATTR_KEY = "croptrail"

#: Dimensions of a 4x4 homogeneous transform. Distinct names, not ("4", "4"): xarray and most
#: labelled-array tools refuse or mishandle a dimension name that appears twice in one array.
POSE = ("pose_row", "pose_col")

#: Dimensions whose size the contract fixes (besides digit names such as "3" or "6").
FIXED_DIMS: dict[str, int] = {"pose_row": 4, "pose_col": 4}


def fixed_size(dim: str) -> int | None:
    """The size a dimension must have, or None for a free one."""
    return int(dim) if dim.isdigit() else FIXED_DIMS.get(dim)


RAW = StoreSpec(
    kind="raw",
    levels=("recording",),
    description="Time-synchronised RGB-D frames, poses at camera stamps and native-rate streams, one group per bag.",
    arrays=(
        ArraySpec("stamp_ns", ("frame",), "int64", "ns", description="camera (colour) stamp, ns since the epoch"),
        ArraySpec(
            "rgb", ("frame", "y", "x", "channel"), "uint8", None, description="colour image, RGB order", zstd_level=1
        ),
        ArraySpec("depth", ("frame", "y", "x"), "uint16", "mm", description="depth aligned to colour, 0 = no reading"),
        ArraySpec("label", ("frame", "y", "x"), "uint8", None, description="class ids, 255 = not annotated"),
        ArraySpec("labeled", ("frame",), "bool", None, description="whether the frame carries an annotation"),
        ArraySpec("wheel_pose", ("frame", *POSE), "float64", "m", description="T_odom_base at each camera stamp"),
        ArraySpec(
            "gt_pose",
            ("frame", *POSE),
            "float64",
            "m",
            required=False,
            description="ground-truth T_world_base at each camera stamp, when the source has one",
        ),
        ArraySpec(
            "rgbd_odom_pose",
            ("frame", *POSE),
            "float64",
            "m",
            required=False,
            description="T_odom_base from the data set's own RGB-D odometry (published BUP20/SB20 layout)",
        ),
        ArraySpec(
            "robot_mask",
            ("y", "x"),
            "bool",
            None,
            required=False,
            description="robot parts in view (published layout's robot_mask.png); their label pixels are 255",
        ),
        ArraySpec(
            "affected",
            ("frame", "y", "x"),
            "uint8",
            None,
            required=False,
            description="per-pixel nuisance flags from the source's ground truth (simulator: /ground_truth/affected), "
            "bits: 1 cast shadow, 2 robot part, 4 motion-blur burst, 8 exposure jump, 16 glare; 0 = clean",
        ),
        ArraySpec("wheel/stamp_ns", ("wheel_sample",), "int64", "ns", description="native-rate odometry stamps"),
        ArraySpec("wheel/pose", ("wheel_sample", *POSE), "float64", "m", description="native-rate T_odom_base"),
        ArraySpec(
            "wheel/twist",
            ("wheel_sample", "6"),
            "float64",
            "m/s, rad/s",
            required=False,
            description="body twist (vx, vy, vz, wx, wy, wz) in base_link",
        ),
        ArraySpec(
            "wheel/twist_covariance",
            ("wheel_sample", "twist_row", "twist_col"),
            "float64",
            None,
            required=False,
            description="the message's twist covariance, row-major (vx..wz), as published (all zeros = unknown)",
        ),
        ArraySpec("imu/stamp_ns", ("imu_sample",), "int64", "ns", required=False, description="IMU stamps"),
        ArraySpec(
            "imu/angular_velocity",
            ("imu_sample", "3"),
            "float64",
            "rad/s",
            required=False,
            description="gyro, in the IMU frame",
        ),
        ArraySpec(
            "imu/linear_acceleration",
            ("imu_sample", "3"),
            "float64",
            "m/s^2",
            required=False,
            description="accelerometer, in the IMU frame",
        ),
    ),
    group_attrs=("K", "distortion", "image_size", "T_base_camera", "class_names", "frame_ids", "topics"),
)

POSES = StoreSpec(
    kind="poses",
    levels=("recording",),
    description=(
        "Camera-rate trajectories per pose source (all T_odom_base, so that Eq. 1 gives the camera motion from "
        "any of them alike) and the quality of every refined frame pair: the consecutive pairs and the gap pairs "
        "(i, i+k), k <= delta_max, of the pose graph. Group attrs `status_names` and `flag_names` spell out the codes."
    ),
    arrays=(
        ArraySpec("stamp_ns", ("frame",), "int64", "ns", description="camera stamps, as in raw.zarr"),
        ArraySpec(
            "wheel",
            ("frame", *POSE),
            "float64",
            "m",
            description="T_odom_base from wheel odometry, as in raw.zarr (NaN where it had none)",
        ),
        ArraySpec(
            "refined",
            ("frame", *POSE),
            "float64",
            "m",
            description="T_odom_base from the factor graph (wheel, gyro and RGB-D odometry factors), anchored at the "
            "first wheel pose",
        ),
        ArraySpec(
            "kiss_icp",
            ("frame", *POSE),
            "float64",
            "m",
            required=False,
            description="T_odom_base of the kiss-icp cross-check, starting at the first wheel pose; absent when it "
            "aborted",
        ),
        ArraySpec(
            "rgbd_odom",
            ("frame", *POSE),
            "float64",
            "m",
            required=False,
            description="T_odom_base of the data set's own RGB-D odometry (published layout's rgbd_odom.csv), as in "
            "raw.zarr (NaN where it had none); absent without one",
        ),
        ArraySpec(
            "gt",
            ("frame", *POSE),
            "float64",
            "m",
            required=False,
            description="ground truth T_world_base, when the raw store has it",
        ),
        ArraySpec("pair/source", ("pair",), "int32", None, description="source frame index i of each pair"),
        ArraySpec("pair/target", ("pair",), "int32", None, description="target frame index j of each pair"),
        ArraySpec(
            "pair/fitness",
            ("pair",),
            "float32",
            None,
            description="fraction of source depth samples landing on matching target depth (0 = no estimate)",
        ),
        ArraySpec(
            "pair/rmse", ("pair",), "float32", "m", description="RMS depth residual of those inliers; NaN = no estimate"
        ),
        ArraySpec(
            "pair/status",
            ("pair",),
            "uint8",
            None,
            description="0 = refined, 1 = fallback: worse than the prior, 2 = fallback: jump beyond the prior, "
            "3 = fallback: unusable frame, 4 = fallback: estimator failed, 5 = down-weighted by the factor "
            "graph's robust kernel; only 0 enters the graph at full weight",
        ),
        ArraySpec(
            "pair/flags",
            ("pair",),
            "uint8",
            None,
            required=False,
            description="bits: 1 = rotation contradicts the gyro, 2 = kiss-icp disagrees, 4 = no wheel prior, "
            "8 = accepted on the geometry-only second try",
        ),
        ArraySpec(
            "pair/motion",
            ("pair", *POSE),
            "float64",
            "m",
            required=False,
            description="T_cj_ci the trajectory was built from: the accepted estimate, else the prior",
        ),
        ArraySpec(
            "pair/prior",
            ("pair", *POSE),
            "float64",
            "m",
            required=False,
            description="T_cj_ci of the prior (wheel, paper Eq. 1; rotation from the gyro when used)",
        ),
        ArraySpec(
            "pair/photometric",
            ("pair",),
            "float32",
            None,
            required=False,
            description="RMS grey residual (0..1) of the estimate's inliers after a brightness fit",
        ),
        ArraySpec(
            "pair/cost",
            ("pair",),
            "float32",
            None,
            required=False,
            description="gate cost of the estimate (truncated depth + grey residuals; lower is better)",
        ),
        ArraySpec("pair/prior_cost", ("pair",), "float32", None, required=False, description="gate cost of the prior"),
        ArraySpec(
            "pair/prior_deviation",
            ("pair",),
            "float32",
            "m",
            required=False,
            description="translation between estimate and prior",
        ),
        ArraySpec(
            "pair/prior_deviation_deg",
            ("pair",),
            "float32",
            "deg",
            required=False,
            description="rotation between estimate and prior",
        ),
        ArraySpec(
            "pair/prior_mahalanobis",
            ("pair",),
            "float32",
            None,
            required=False,
            description="distance of the estimate from the prior in sigmas of both noise models (the pre-filter's "
            "measure; NaN = no estimate or no wheel prior)",
        ),
        ArraySpec(
            "pair/sigma_translation",
            ("pair",),
            "float32",
            "m",
            required=False,
            description="1-sigma translation uncertainty of the estimate from its information matrix (NaN = none)",
        ),
        ArraySpec(
            "pair/sigma_rotation_deg",
            ("pair",),
            "float32",
            "deg",
            required=False,
            description="1-sigma rotation uncertainty of the estimate",
        ),
        ArraySpec(
            "pair/weight",
            ("pair",),
            "float32",
            None,
            required=False,
            description="robust-kernel weight of the estimate in the optimised graph (1 = full; NaN = not in it)",
        ),
    ),
    group_attrs=("T_base_camera",),
    extra={
        "group attrs also written": "K, status_names, flag_names, method, prior, delta_max, kiss_icp (status, "
        "message, tracking), fusion (method, converged, message, wheel_noise), "
        "reference, warnings",
        "provenance": "attrs['croptrail']['extract_run']: fingerprint of the raw store (data_schema.provenance)",
    },
)

SEQUENCES = StoreSpec(
    kind="sequences",
    levels=("spacing",),
    description="N-frame sample sequences ending on a labelled frame, per spacing mode (paper Eq. 8).",
    arrays=(
        ArraySpec("recording", ("sample",), "int32", None, description="index into attrs['recordings']"),
        ArraySpec(
            "frames",
            ("sample", "position"),
            "int32",
            None,
            description="frame indices into the raw recording, oldest first; the last one is labelled",
        ),
        ArraySpec("split", ("sample",), "uint8", None, description="index into attrs['splits']"),
        ArraySpec("variant", ("sample",), "int32", None, description="seeded draw number for this labelled frame"),
        ArraySpec(
            "clamped",
            ("sample",),
            "uint8",
            None,
            required=False,
            description="leading positions clamped to frame 0 at the recording start (0 = full history)",
        ),
    ),
    group_attrs=("delta_max", "seed", "length"),
    root_attrs=("recordings", "splits"),
    extra={
        "group attrs also written": "variants, start_policy (clamp | drop)",
        "provenance": "attrs['croptrail']['extract_run']: fingerprint of the raw store (data_schema.provenance)",
    },
)

#: Stored value of an invalid (du, dv) in ``registration/shift``: int16's minimum, never a valid code.
SHIFT_INVALID = -32768

REGISTRATION = StoreSpec(
    kind="registration",
    levels=("source", "spacing"),
    description=(
        "Cached shift matrices (paper's Delta) and target depth for every consecutive pair of every sample; "
        "sample k is sample k of sequences.zarr/<spacing>, pair p maps frames[p] to frames[p + 1]."
    ),
    arrays=(
        ArraySpec(
            "shift",
            ("sample", "pair", "y", "x", "uv"),
            "int16",
            "px",
            description="(du, dv) from each source pixel to its target pixel, fixed point: value x "
            "attrs['scale_factor'] px; -32768 = invalid",
        ),
        ArraySpec(
            "target_depth",
            ("sample", "pair", "y", "x"),
            "uint16",
            "mm",
            description="depth of each source pixel in the target camera; 0 = invalid or unknown",
        ),
        ArraySpec(
            "valid_fraction",
            ("sample", "pair"),
            "float32",
            None,
            description="share of source pixels with a valid shift",
        ),
        ArraySpec("recording", ("sample",), "int32", None, description="as sequences.zarr: index into its recordings"),
        ArraySpec(
            "frames", ("sample", "position"), "int32", None, description="as sequences.zarr: the sample's frames"
        ),
    ),
    group_attrs=("pose_source", "spacing"),
    root_attrs=("recordings",),
    extra={
        "shift encoding": "int16 fixed point (CF-style scale_factor, a power of two chosen per image size so that "
        "every in-image shift fits; 1/32 px at 640x480), not float16: float16 rounds shifts of "
        "128-256 px by up to 0.0625 px",
        "provenance": "attrs['croptrail']['extract_run'] and the fingerprints of the poses and sequences used",
    },
)

#: ``predictions.zarr/<recording>/confidence``: probability = stored value / CONFIDENCE_SCALE.
CONFIDENCE_SCALE = 255

PREDICTIONS = StoreSpec(
    kind="predictions",
    levels=("recording",),
    description=(
        "A trained model's label map and confidence for every frame of every recording, predicted in time order "
        "with the model's state carried from frame to frame (`croptrail predict`), at the network's input size "
        "(group attr `image_size`, width x height). Root attr `model`: which trained folder and checkpoint made them."
    ),
    arrays=(
        ArraySpec(
            "stamp_ns", ("frame",), "int64", "ns", description="camera stamps of the source frames, as in raw.zarr"
        ),
        ArraySpec(
            "label",
            ("frame", "y", "x"),
            "uint8",
            None,
            description="predicted class ids (argmax of the logits), indices into the group attr `class_names`",
        ),
        ArraySpec(
            "confidence",
            ("frame", "y", "x"),
            "uint8",
            None,
            description="max softmax probability, quantised: probability = stored value / 255 (rounded to nearest)",
        ),
    ),
    group_attrs=("class_names", "image_size", "frames", "pose_source"),
    root_attrs=("model",),
    extra={
        "group attrs also written": "source_size (camera width x height), invalid_pairs (frame pairs without a "
        "usable pose: Δ all invalid)",
        "root attrs": "model: name, experiment, preset, folder, checkpoint, checkpoint_sha256, size, mode",
        "provenance": "attrs['croptrail']['extract_run'] and the inputs' fingerprints (data_schema.provenance)",
    },
)

SPECS: dict[str, StoreSpec] = {spec.kind: spec for spec in (RAW, POSES, SEQUENCES, REGISTRATION, PREDICTIONS)}


def spec_for(kind: str) -> StoreSpec:
    """The spec of a store kind; a clear error for an unknown one."""
    try:
        return SPECS[kind]
    except KeyError:
        raise KeyError(f"unknown store kind {kind!r}; croptrail stores are: {', '.join(SPECS)}") from None
