"""Extraction of one bag into one raw.zarr group, in two passes.

Pass 1 (:mod:`stages.extract.index`) reads every small message fully and only the header stamps of
image messages, so all checks (topics, calibration, extrinsics, stamps, odometry coverage) fail before
any pixel is decoded. Pass 2 (here) decodes exactly the frames the plan keeps and writes them shard by
shard, then the group's attributes as one :class:`~data_schema.raw.RawAttrs`.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.highlevel import AnyReader

from data_schema.geometry import interpolate_poses
from data_schema.raw import FrameArrays, RawAttrs, RawRecordingWriter
from data_schema.spec import UNLABELED
from data_schema.store import DEFAULT_SHARD_FRAMES, ZArray
from stages.extract.bagio import bag_size, deserialize, open_bag, read_messages
from stages.extract.config import ExtractConfig
from stages.extract.decode import decode_any, decode_compressed_depth, depth_to_mm
from stages.extract.errors import DecodeError, ExtractError
from stages.extract.index import IMAGE_ROLES, BagIndex, index_bag, parse_camera_info
from stages.extract.sync import FramePlan, clean_stamps, plan_frames


@dataclass(frozen=True)
class ExtractJob:
    bag: str
    name: str
    config: ExtractConfig
    store_path: str
    class_names: list[str] | None = None


@dataclass
class RecordingSummary:
    name: str
    bag: str
    frames: int
    labelled: int
    colour_messages: int
    dropped: dict[str, int]
    colour_rate_hz: float
    stamp_jitter_ms: float
    odometry_coverage: float
    imu_samples: int
    has_ground_truth: bool
    warnings: list[str] = field(default_factory=list)  # notes for the user: extraction went on regardless
    robot_pixels: int = 0  # pixels of the robot mask (their labels are set to ignore), 0 without one

    def stored(self) -> dict[str, Any]:
        """The summary as a group stores it (``RawAttrs.summary``): all but the name and source, which it has."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("name", "bag")}


# ----------------------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class Calibration:
    """The camera as the bag (or params) describe it; the image size is CameraInfo's, 0 x 0 when unknown.

    The size the frames really have is what pass 2 decodes (:class:`FramesWritten`), checked against this.
    """

    K: NDArray[np.float64]
    distortion: NDArray[np.float64]
    width: int
    height: int
    camera_frame: str
    T_base_camera: NDArray[np.float64]
    T_base_imu: NDArray[np.float64] | None


def calibration(index: BagIndex, path: Path, config: ExtractConfig) -> Calibration:
    """Intrinsics from CameraInfo (else extract.K), extrinsics from extract.T_base_camera (else /tf_static)."""
    info = index.camera_info
    if info is None and config.K is None:
        raise ExtractError(
            f"{path} has no sensor_msgs/CameraInfo topic, so the intrinsics are unknown. Record the camera_info "
            "topic, or give extract.K (3x3) in params."
        )
    if info is not None:
        parsed = parse_camera_info(info, f"{path} ({index.roles.get('camera_info', 'camera_info')})")
        K, distortion, width, height, frame = parsed.K, parsed.distortion, parsed.width, parsed.height, parsed.frame
    else:
        K, distortion, width, height, frame = np.asarray(config.K), np.zeros(5), 0, 0, index.color_frame
    if config.T_base_camera is not None:
        T_base_camera = np.asarray(config.T_base_camera, dtype=np.float64)
    else:
        T = index.static_tf.lookup(config.base_frame, frame) if frame else None
        if T is None:
            known = sorted(index.static_tf.frames) or "none"
            raise ExtractError(
                f"{path}: no /tf_static chain from {config.base_frame!r} to the camera frame {frame!r} "
                f"(static frames: {known}). Give extract.T_base_camera (4x4, camera optical frame in the base "
                "frame) in params, or set extract.base_frame."
            )
        T_base_camera = T
    T_base_imu = index.static_tf.lookup(config.base_frame, index.imu_frame) if index.imu_frame else None
    return Calibration(K, distortion, width, height, frame, T_base_camera, T_base_imu)


# ---------------------------------------------------------------------------------------------- pass 2


def extract_recording(job: ExtractJob, on_frames: Callable[[int], None] | None = None) -> RecordingSummary:
    """Both passes over one bag: its group in the store, and a summary whose notes say what was odd.

    ``on_frames(n)`` is told of every shard of ``n`` frames written (the progress display counts frames).
    """
    path, config = Path(job.bag), job.config
    with open_bag(path) as reader:
        index = index_bag(reader, path, config)
        calib = calibration(index, path, config)
        notes = list(index.warnings)
        color = clean_stamps(np.asarray(index.images["color"].stamps, dtype=np.int64))
        if color.reordered or color.duplicates:
            found = (["out of order (sorted)"] if color.reordered else []) + (
                [f"{color.duplicates} duplicate stamp(s) (later messages dropped)"] if color.duplicates else []
            )
            notes.append(f"{path.name}: color stamps on {index.roles['color']} were {' and '.join(found)}")
        if len(color.stamps) < 2:
            raise ExtractError(
                f"{path}: the color topic {index.roles['color']} has {len(color.stamps)} messages; need at least 2."
            )
        period = float(np.median(np.diff(color.stamps)))
        tolerance = int(config.sync_tolerance_ms * 1e6) if config.sync_tolerance_ms else int(period / 2)
        labels = index.images.get("labels")
        affected = index.images.get("affected")
        plan = plan_frames(
            color,
            np.asarray(index.images["depth"].stamps, dtype=np.int64),
            np.asarray(labels.stamps, dtype=np.int64) if labels else None,
            index.odom_stamps,
            index.odom_poses,
            tolerance,
            int(config.odom_gap_s * 1e9),
            np.asarray(affected.stamps, dtype=np.int64) if affected else None,
        )
        if len(plan.stamp_ns) == 0:
            raise ExtractError(
                f"{path}: no frame is left after synchronisation ({plan.dropped}). Color stamps span "
                f"[{color.stamps[0]}, {color.stamps[-1]}] ns, odometry "
                f"[{index.odom_stamps[0]}, {index.odom_stamps[-1]}] ns, "
                f"depth has {len(index.images['depth'].stamps)} messages: the streams do not overlap in time "
                "(try extract.stamps: receive if header stamps are broken)."
            )
        writer = RawRecordingWriter.attach(job.store_path, job.name)
        robot = _robot_mask(reader, index, path, (calib.height, calib.width)) if "robot_mask" in index.roles else None
        written = _write_frames(reader, index, plan, calib, writer, config, path, on_frames, robot)
        if robot is not None:
            writer.robot_mask(robot)
        if written.labelled and not job.class_names:
            notes.append(
                f"{written.labelled} labelled frame(s) but no class names: the label ids have no meaning and train "
                "refuses the store. Set params extract.class_names (e.g. [background, crop, weed]) and extract again"
            )
        _write_streams(writer, index)
        gt_frames = None
        if index.gt_stamps is not None and index.gt_poses is not None:
            gt_frames, _ = interpolate_poses(index.gt_stamps, index.gt_poses, plan.stamp_ns, outside="drop")
            writer.gt_pose(gt_frames)
        summary = RecordingSummary(
            name=job.name,
            bag=str(path),
            frames=len(plan.stamp_ns),
            labelled=written.labelled,
            colour_messages=len(index.images["color"].stamps),
            dropped=plan.dropped,
            colour_rate_hz=1e9 / period,
            stamp_jitter_ms=float(np.std(np.diff(color.stamps)) / 1e6),
            odometry_coverage=_coverage(color.stamps, index.odom_stamps),
            imu_samples=0 if index.imu is None else len(index.imu.stamp_ns),
            has_ground_truth=gt_frames is not None,
            warnings=notes,
            robot_pixels=0 if robot is None else int(robot.sum()),
        )
        writer.finish(_group_attrs(job, index, calib, written, summary, path))
    return summary


def _coverage(color: NDArray[np.int64], odom: NDArray[np.int64]) -> float:
    span = color[-1] - color[0]
    covered = max(0, min(color[-1], odom[-1]) - max(color[0], odom[0]))
    return float(covered / span) if span > 0 else 1.0


@dataclass(frozen=True)
class FramesWritten:
    """What pass 2 found out: the labelled frames written and the size the images really have."""

    labelled: int
    width: int
    height: int


def _write_frames(
    reader: AnyReader,
    index: BagIndex,
    plan: FramePlan,
    calib: Calibration,
    writer: RawRecordingWriter,
    config: ExtractConfig,
    path: Path,
    on_frames: Callable[[int], None] | None = None,
    robot: NDArray[np.bool_] | None = None,
) -> FramesWritten:
    """Decode the planned frames in bag order and write them one shard at a time (labels under the robot mask,
    when the bag has one, become 255: robot parts are not what the annotation is about)."""
    n = len(plan.stamp_ns)
    probe_h, probe_w = calib.height, calib.width
    need: dict[str, dict[int, list[int]]] = {"color": {}, "depth": {}, "labels": {}, "affected": {}}
    for f in range(n):
        need["color"].setdefault(int(plan.color_ordinal[f]), []).append(f)
        need["depth"].setdefault(int(plan.depth_ordinal[f]), []).append(f)
        if plan.label_ordinal[f] >= 0:
            need["labels"].setdefault(int(plan.label_ordinal[f]), []).append(f)
        if plan.affected_ordinal is not None and plan.affected_ordinal[f] >= 0:
            need["affected"].setdefault(int(plan.affected_ordinal[f]), []).append(f)
    role_of = {index.roles[r]: r for r in IMAGE_ROLES if r in index.roles and r != "robot_mask"}
    ordinal = {r: 0 for r in role_of.values()}
    arrays: FrameArrays | None = None
    pending: dict[int, dict[str, NDArray[Any]]] = {}
    # Writer threads: compressing shard k (zstd releases the GIL) overlaps reading shard k+1, and the
    # colour and depth arrays of a shard compress on separate cores.
    writes = ThreadPoolExecutor(max_workers=2)
    in_flight: list[list[Future[None]]] = []
    shard = DEFAULT_SHARD_FRAMES
    next_shard = 0
    labelled = 0
    connections = [c for c in reader.connections if c.topic in role_of]
    for conn, _, raw in read_messages(reader, connections, path):
        role = role_of[conn.topic]
        k = ordinal[role]
        ordinal[role] += 1
        frames = need[role].get(k)
        if not frames:
            continue
        msg = deserialize(reader, raw, conn.msgtype, path)
        try:
            image = _decode(role, msg, conn.msgtype, config, path, k)
        except DecodeError as exc:  # the decoders know the message, not where it sits in the bag
            raise DecodeError(f"{path}: {role} message {k} on {conn.topic}: {exc}") from None
        if not arrays:
            probe_h, probe_w = image.shape[:2]
            if calib.width and (probe_w, probe_h) != (calib.width, calib.height):
                raise ExtractError(
                    f"{path}: images are {probe_w}x{probe_h} but CameraInfo says {calib.width}x{calib.height}."
                )
            arrays = writer.frame_arrays(n, probe_h, probe_w, affected=plan.affected_ordinal is not None)
        if image.shape[:2] != (probe_h, probe_w):
            raise ExtractError(
                f"{path}: {role} message {k} on {conn.topic} is {image.shape[1]}x{image.shape[0]}, but frames are "
                f"{probe_w}x{probe_h}. croptrail needs depth aligned to color (e.g. /camera/aligned_depth_to_color)."
            )
        for f in frames:
            pending.setdefault(f, {})[role] = image
        while next_shard * shard < n and _shard_ready(pending, next_shard, shard, n, plan):
            frames_of_shard = _take_shard(pending, next_shard, shard, n)
            if len(in_flight) >= 2:  # bound memory: at most two shards waiting for the writers
                _wait(in_flight.pop(0))
            labelled += sum("labels" in f for f in frames_of_shard)
            assert arrays is not None  # laid out on the first image, before any shard is ready
            in_flight.append(_flush(writes, arrays, frames_of_shard, next_shard * shard, robot))
            next_shard += 1
            if on_frames is not None:
                on_frames(len(frames_of_shard))
    for futures in in_flight:
        _wait(futures)
    writes.shutdown()
    if next_shard * shard < n:
        missing = [
            f
            for f in range(next_shard * shard, n)
            if "color" not in pending.get(f, {}) or "depth" not in pending.get(f, {})
        ]
        raise ExtractError(
            f"{path}: {len(missing)} planned frames were not found on the second pass; the bag changed while reading?"
        )
    labeled = np.zeros(n, dtype=bool)
    labeled[plan.label_ordinal >= 0] = True
    writer.frame_table(plan.stamp_ns, labeled, plan.wheel_pose)
    return FramesWritten(labelled, width=probe_w, height=probe_h)


def _shard_ready(pending: dict[int, dict[str, NDArray[Any]]], s: int, shard: int, n: int, plan: FramePlan) -> bool:
    for f in range(s * shard, min(n, (s + 1) * shard)):
        got = pending.get(f, {})
        if "color" not in got or "depth" not in got or (plan.label_ordinal[f] >= 0 and "labels" not in got):
            return False
        if plan.affected_ordinal is not None and plan.affected_ordinal[f] >= 0 and "affected" not in got:
            return False
    return True


def _take_shard(
    pending: dict[int, dict[str, NDArray[Any]]], s: int, shard: int, n: int
) -> list[dict[str, NDArray[Any]]]:
    return [pending.pop(f) for f in range(s * shard, min(n, (s + 1) * shard))]


def _flush(
    pool: ThreadPoolExecutor,
    arrays: FrameArrays,
    frames: list[dict[str, NDArray[Any]]],
    lo: int,
    robot: NDArray[np.bool_] | None = None,
) -> list[Future[None]]:
    """Write one whole shard of each array (never a read-modify-write of a shard)."""
    hi = lo + len(frames)

    def put(array: ZArray, data: NDArray[Any]) -> None:
        array[lo:hi] = data

    futures = [
        pool.submit(put, arrays.rgb, np.stack([f["color"] for f in frames])),
        pool.submit(put, arrays.depth, np.stack([f["depth"] for f in frames])),
    ]
    if any("labels" in f for f in frames):
        h, w = frames[0]["depth"].shape
        labels = np.stack([f.get("labels", np.full((h, w), UNLABELED, np.uint8)) for f in frames])
        if robot is not None:
            labels[:, robot] = UNLABELED
        futures.append(pool.submit(put, arrays.label, labels))
    if arrays.affected is not None and any("affected" in f for f in frames):
        h, w = frames[0]["depth"].shape
        flags = np.stack([f.get("affected", np.zeros((h, w), np.uint8)) for f in frames])
        futures.append(pool.submit(put, arrays.affected, flags))
    return futures


def _wait(futures: list[Future[None]]) -> None:
    for future in futures:
        future.result()  # re-raises a write error here, in the stage's thread


def _decode(role: str, msg: Any, msgtype: str, config: ExtractConfig, path: Path, k: int) -> NDArray[Any]:
    if role == "depth" and "compresseddepth" in str(getattr(msg, "format", "")).lower():
        return decode_compressed_depth(msg, depth_scale=config.depth_scale)  # already millimetres
    image = decode_any(msg, msgtype)
    if role == "color":
        if image.ndim == 2:  # a mono camera: replicate so every consumer sees RGB
            image = np.repeat(image[..., None], 3, axis=2)
        return image
    if role == "depth":
        encoding = getattr(msg, "encoding", "16UC1") or "16UC1"
        return depth_to_mm(image, "16UC1" if image.dtype == np.uint16 else encoding, config.depth_scale)
    if image.ndim != 2 or image.dtype != np.uint8:
        what = "labels must be mono8 class ids" if role == "labels" else "nuisance flags must be mono8 bits"
        raise ExtractError(f"{path}: {role} message {k} is {image.dtype} {image.shape}; {what}.")
    return image


def _robot_mask(reader: AnyReader, index: BagIndex, path: Path, size: tuple[int, int]) -> NDArray[np.bool_]:
    """The robot mask topic's first message (it is latched: one mask for the recording), non-zero = robot."""
    topic = index.roles["robot_mask"]
    connections = [c for c in reader.connections if c.topic == topic]
    for conn, _, raw in read_messages(reader, connections, path):
        image = decode_any(deserialize(reader, raw, conn.msgtype, path), conn.msgtype)
        if image.ndim != 2 or image.dtype != np.uint8 or (size[0] and image.shape != size):
            raise ExtractError(
                f"{path}: the robot mask on {topic} is {image.shape[1]}x{image.shape[0]}"
                f"{'' if image.ndim == 2 else ' with channels'} {image.dtype}, the images are {size[1]}x{size[0]}: it "
                "must be one mono8 image of the images' size (non-zero = robot). Name another topic as "
                "extract.topics.robot_mask, or leave it out."
            )
        return np.asarray(image > 0)
    raise ExtractError(f"{path}: the robot mask topic {topic} has no message.")


def _write_streams(writer: RawRecordingWriter, index: BagIndex) -> None:
    """The native-rate wheel odometry and IMU, untouched (refine fuses them at their own rate)."""
    writer.wheel(index.odom_stamps, index.odom_poses, index.odom_twist, index.odom_twist_covariance)
    if index.imu is not None:
        writer.imu(index.imu.stamp_ns, index.imu.angular_velocity, index.imu.linear_acceleration)


def _group_attrs(
    job: ExtractJob,
    index: BagIndex,
    calib: Calibration,
    written: FramesWritten,
    summary: RecordingSummary,
    path: Path,
) -> RawAttrs:
    """The recording's attributes, from values: the camera as calibrated, at the size the frames have."""
    return RawAttrs(
        K=calib.K.tolist(),
        distortion=calib.distortion.tolist(),
        image_size=[written.width, written.height],
        T_base_camera=calib.T_base_camera.tolist(),
        T_base_imu=None if calib.T_base_imu is None else calib.T_base_imu.tolist(),
        class_names=job.class_names or [],
        frame_ids={
            "odom": index.odom_frame,
            "base": job.config.base_frame,
            "camera": calib.camera_frame,
            "imu": index.imu_frame,
        },
        topics=index.roles,
        depth_units="mm",
        source={"bag": str(path), "size_bytes": bag_size(path)},
        summary=summary.stored(),
    )
