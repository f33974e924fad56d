"""Extraction of one bag into one raw.zarr group, in two passes.

Pass 1 (index) reads every small message fully and only the header stamps of image messages, so all
checks (topics, calibration, extrinsics, stamps, odometry coverage) fail before any pixel is decoded.
Pass 2 decodes exactly the frames the plan keeps and writes them shard by shard.
"""

from __future__ import annotations

import warnings
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation

from data_schema.geometry import interpolate_poses, make_pose, read_tum
from data_schema.spec import UNLABELED
from data_schema.store import DEFAULT_SHARD_FRAMES, StoreWriter
from stages.extract.bagio import bag_size, header_stamp_ns, is_bz2_compressed, is_ros1, open_bag
from stages.extract.config import ExtractConfig
from stages.extract.decode import decode_any, decode_compressed_depth, depth_to_mm
from stages.extract.discovery import assign_roles
from stages.extract.errors import ExtractError
from stages.extract.sync import FramePlan, clean_stamps, plan_frames
from stages.extract.tf import TransformTree, transform_to_matrix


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
    warnings: list[str] = field(default_factory=list)


@dataclass
class _Stream:
    """Header (or receive) stamps of one image topic, in message order."""

    topic: str
    msgtype: str
    stamps: list[int] = field(default_factory=list)


@dataclass
class BagIndex:
    roles: dict[str, str]
    msgtypes: dict[str, str]
    images: dict[str, _Stream]
    camera_info: Any | None
    static_tf: TransformTree
    odom_stamps: NDArray[np.int64]
    odom_poses: NDArray[np.float64]
    odom_twist: NDArray[np.float64] | None
    odom_twist_covariance: NDArray[np.float64] | None  # [n, 6, 6] as published (ROS: all zeros = unknown)
    gt_stamps: NDArray[np.int64] | None
    gt_poses: NDArray[np.float64] | None
    imu: dict[str, NDArray[Any]] | None
    imu_frame: str | None
    odom_frame: str
    warnings: list[str]
    color_frame: str = ""  # header frame of the colour images: the camera frame when there is no CameraInfo


# ---------------------------------------------------------------------------------------------- pass 1


def index_bag(reader: AnyReader, path: Path, config: ExtractConfig, require_rgbd: bool = True) -> BagIndex:
    """Pass 1. ``require_rgbd=False`` reads the pose/IMU/tf streams of any bag (e.g. a LiDAR robot's)."""
    msgtypes = {c.topic: c.msgtype for c in reader.connections}
    roles = assign_roles(msgtypes, config.topics.model_dump())
    notes: list[str] = []
    for role, topic in roles.items():
        if topic not in msgtypes:
            raise ExtractError(
                f"{path}: topic {topic!r} given for role '{role}' is not in the bag; it has {sorted(msgtypes)}."
            )
    known_types = getattr(getattr(reader, "typestore", None), "fielddefs", None)
    for role, topic in roles.items():
        if known_types is not None and msgtypes[topic] not in known_types:
            raise ExtractError(
                f"{path}: topic {topic!r} (role '{role}') has message type {msgtypes[topic]}, whose definition is neither "
                "in the bag nor among the standard ROS 2 types croptrail knows, so it cannot be read. Choose another "
                f"topic for extract.topics.{role}."
            )
    if require_rgbd:
        _require_rgbd(roles, msgtypes, path, config)
    if is_bz2_compressed(reader):
        notes.append(f"{path.name} is bz2-compressed: reading is ~100x slower than lz4 (`rosbag compress --lz4` first)")
        warnings.warn(notes[-1], stacklevel=1)

    ros1 = is_ros1(reader)
    image_roles = {r: roles[r] for r in ("color", "depth", "labels") if r in roles}
    images = {r: _Stream(t, msgtypes[t]) for r, t in image_roles.items()}
    by_topic = {t: r for r, t in image_roles.items()}
    camera_info = None
    tree, dynamic = TransformTree(), TransformTree()
    odom: list[tuple[int, NDArray[np.float64], NDArray[np.float64]]] = []
    odom_tf: list[tuple[int, NDArray[np.float64]]] = []
    gt: list[tuple[int, NDArray[np.float64]]] = []
    imu: list[tuple[int, tuple[float, ...], tuple[float, ...]]] = []
    odom_frame, imu_frame, color_frame = "odom", None, None
    wanted = {roles[r] for r in roles}
    connections = [c for c in reader.connections if c.topic in wanted]
    try:
        for conn, receive_ns, raw in reader.messages(connections=connections):
            topic = conn.topic
            if topic in by_topic:
                stamp = (
                    receive_ns
                    if config.stamps == "receive"
                    else header_stamp_ns(raw, ros1, lambda r: reader.deserialize(r, conn.msgtype))
                )
                images[by_topic[topic]].stamps.append(int(stamp))
                if color_frame is None and by_topic[topic] == "color":  # one full read: its frame_id
                    color_frame = str(reader.deserialize(raw, conn.msgtype).header.frame_id).lstrip("/")
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = receive_ns if config.stamps == "receive" or not hasattr(msg, "header") else _stamp(msg.header.stamp)
            if topic == roles.get("camera_info") and camera_info is None:
                camera_info = msg
            elif topic in (roles.get("tf_static"),):
                for t in msg.transforms:
                    tree.add(t)
            elif topic == roles.get("tf"):
                for t in msg.transforms:
                    if t.child_frame_id.lstrip("/") == config.base_frame:
                        odom_tf.append(
                            (
                                _stamp(t.header.stamp) if config.stamps == "header" else receive_ns,
                                transform_to_matrix(t.transform),
                            )
                        )
                        odom_frame = t.header.frame_id.lstrip("/")
                    else:
                        dynamic.add(t)
            elif topic == roles.get("odom"):
                odom.append((stamp, _pose_matrix(msg.pose.pose), _twist_with_covariance(msg.twist)))
                odom_frame = msg.header.frame_id.lstrip("/") or odom_frame
            elif topic == roles.get("ground_truth"):
                gt.append((stamp, _pose_matrix(msg.pose.pose)))
            elif topic == roles.get("imu"):
                imu.append((stamp, _xyz(msg.angular_velocity), _xyz(msg.linear_acceleration)))
                imu_frame = msg.header.frame_id.lstrip("/")
    except ExtractError:
        raise
    except Exception as exc:  # a truncated chunk, a type without definition, a corrupt record
        raise ExtractError(
            f"{path}: reading failed part-way ({type(exc).__name__}: {exc}). The bag may be truncated or hold message "
            "types without definitions; re-record or repair it (`rosbag reindex`), or restrict extract.topics."
        ) from None

    odom_cov = None
    if "odom" in roles:
        odom_stamps, odom_poses, twist_and_cov = _columns(odom, path, "odometry")
        odom_twist, odom_cov = twist_and_cov[:, :6], twist_and_cov[:, 6:].reshape(-1, 6, 6)
    elif odom_tf or require_rgbd:
        odom_stamps, odom_poses, _ = _columns(
            [(s, T, np.zeros(6)) for s, T in odom_tf], path, f"/tf {odom_frame} -> {config.base_frame}"
        )
        odom_twist = None
    else:  # a stream-only read of a bag without odometry
        odom_stamps, odom_poses, odom_twist = np.zeros(0, np.int64), np.zeros((0, 4, 4)), None
    gt_stamps = gt_poses = None
    if gt:
        gt_stamps, gt_poses, _ = _columns([(s, T, np.zeros(6)) for s, T in gt], path, "ground truth")
    elif config.gt_tum:
        gt_stamps, gt_poses = read_tum(config.gt_tum)
    imu_arrays = None
    if imu:
        stamps = np.array([s for s, _, _ in imu], dtype=np.int64)
        order = np.argsort(stamps, kind="stable")
        imu_arrays = {
            "stamp_ns": stamps[order],
            "angular_velocity": np.array([g for _, g, _ in imu])[order],
            "linear_acceleration": np.array([a for _, _, a in imu])[order],
        }
    elif "imu" not in roles:
        notes.append(f"{path.name} has no IMU topic: imu/ is left out")
    return BagIndex(
        roles=roles,
        msgtypes=msgtypes,
        images=images,
        camera_info=camera_info,
        static_tf=tree,
        odom_stamps=odom_stamps,
        odom_poses=odom_poses,
        odom_twist=odom_twist,
        odom_twist_covariance=odom_cov,
        gt_stamps=gt_stamps,
        gt_poses=gt_poses,
        imu=imu_arrays,
        imu_frame=imu_frame,
        odom_frame=odom_frame,
        warnings=notes,
        color_frame=color_frame or "",
    )


def _require_rgbd(roles: dict[str, str], msgtypes: dict[str, str], path: Path, config: ExtractConfig) -> None:
    """Fail before any work when the bag cannot give RGB-D frames with odometry."""
    if "color" not in roles:
        image_like = sorted(t for t, m in msgtypes.items() if "Image" in m)
        raise ExtractError(
            f"{path} has no colour image topic (sensor_msgs/Image or CompressedImage); its topics are "
            f"{sorted(msgtypes)}{' (image-like: ' + str(image_like) + ')' if image_like else ''}. "
            "croptrail extract needs RGB-D recordings; set extract.topics.color if discovery missed it."
        )
    if "depth" not in roles:
        raise ExtractError(
            f"{path} has no depth image topic (a topic with 'depth' in its name); set extract.topics.depth."
        )
    if "odom" not in roles and "tf" not in roles:
        raise ExtractError(
            f"{path} has no wheel odometry (nav_msgs/Odometry or /tf odom -> {config.base_frame}); set extract.topics.odom."
        )


def _stamp(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _xyz(v: Any) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def _pose_matrix(pose: Any) -> NDArray[np.float64]:
    q = pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    if not np.isfinite(quat).all() or np.linalg.norm(quat) < 1e-9:
        quat = np.array([0.0, 0.0, 0.0, 1.0])
    return make_pose(Rotation.from_quat(quat).as_matrix(), [pose.position.x, pose.position.y, pose.position.z])


def _twist(twist: Any) -> NDArray[np.float64]:
    return np.array([*_xyz(twist.linear), *_xyz(twist.angular)])


def _twist_with_covariance(twist: Any) -> NDArray[np.float64]:
    """(vx, vy, vz, wx, wy, wz) then the 36 entries of the row-major twist covariance, as published."""
    cov = np.asarray(twist.covariance, dtype=np.float64).reshape(-1)
    if cov.size != 36:
        cov = np.full(36, np.nan)
    return np.concatenate([_twist(twist.twist), cov])


def _columns(samples: list[tuple[int, NDArray[np.float64], NDArray[np.float64]]], path: Path, what: str):  # noqa: ANN202
    if not samples:
        raise ExtractError(
            f"{path}: the {what} topic holds no messages; croptrail needs wheel odometry at camera stamps."
        )
    stamps = np.array([s for s, _, _ in samples], dtype=np.int64)
    clean = clean_stamps(stamps)
    if clean.duplicates or clean.reordered:
        warnings.warn(
            f"{path.name}: {what} stamps were out of order or duplicated; sorted, {clean.duplicates} duplicates dropped",
            stacklevel=1,
        )
    poses = np.stack([samples[i][1] for i in clean.ordinals])
    twist = np.stack([samples[i][2] for i in clean.ordinals])
    return clean.stamps, poses, twist


# ----------------------------------------------------------------------------------------- calibration


@dataclass
class Calibration:
    K: NDArray[np.float64]
    distortion: NDArray[np.float64]
    width: int
    height: int
    camera_frame: str
    T_base_camera: NDArray[np.float64]
    T_base_imu: NDArray[np.float64] | None


def calibration(index: BagIndex, path: Path, config: ExtractConfig) -> Calibration:
    info = index.camera_info
    if info is None and config.K is None:
        raise ExtractError(
            f"{path} has no sensor_msgs/CameraInfo topic, so the intrinsics are unknown. Record the camera_info topic, "
            "or give extract.K (3x3) in params."
        )
    if info is not None:
        K = np.asarray(getattr(info, "k", getattr(info, "K", None)), dtype=np.float64).reshape(3, 3)
        distortion = np.asarray(getattr(info, "d", getattr(info, "D", [])), dtype=np.float64)
        width, height, frame = int(info.width), int(info.height), info.header.frame_id.lstrip("/")
    else:
        K, distortion, width, height, frame = np.asarray(config.K), np.zeros(5), 0, 0, index.color_frame
    if config.T_base_camera is not None:
        T_base_camera = np.asarray(config.T_base_camera, dtype=np.float64)
    else:
        T = index.static_tf.lookup(config.base_frame, frame) if frame else None
        if T is None:
            known = sorted(index.static_tf.frames) or "none"
            raise ExtractError(
                f"{path}: no /tf_static chain from {config.base_frame!r} to the camera frame {frame!r} (static frames: {known}). "
                "Give extract.T_base_camera (4x4, camera optical frame in the base frame) in params, or set extract.base_frame."
            )
        T_base_camera = T
    T_base_imu = index.static_tf.lookup(config.base_frame, index.imu_frame) if index.imu_frame else None
    return Calibration(K, distortion, width, height, frame, T_base_camera, T_base_imu)


# ---------------------------------------------------------------------------------------------- pass 2


def extract_recording(job: ExtractJob) -> RecordingSummary:
    path, config = Path(job.bag), job.config
    with warnings.catch_warnings(record=True) as caught, open_bag(path) as reader:
        warnings.simplefilter("always")
        index = index_bag(reader, path, config)
        calib = calibration(index, path, config)
        color = clean_stamps(np.asarray(index.images["color"].stamps, dtype=np.int64))
        if color.reordered or color.duplicates:
            found = (["out of order (sorted)"] if color.reordered else []) + (
                [f"{color.duplicates} duplicate stamp(s) (later messages dropped)"] if color.duplicates else []
            )
            warnings.warn(
                f"{path.name}: colour stamps on {index.roles['color']} were {' and '.join(found)}", stacklevel=1
            )
        if len(color.stamps) < 2:
            raise ExtractError(
                f"{path}: the colour topic {index.roles['color']} has {len(color.stamps)} messages; need at least 2."
            )
        period = float(np.median(np.diff(color.stamps)))
        tolerance = int(config.sync_tolerance_ms * 1e6) if config.sync_tolerance_ms else int(period / 2)
        labels = index.images.get("labels")
        plan = plan_frames(
            color,
            np.asarray(index.images["depth"].stamps, dtype=np.int64),
            np.asarray(labels.stamps, dtype=np.int64) if labels else None,
            index.odom_stamps,
            index.odom_poses,
            tolerance,
            int(config.odom_gap_s * 1e9),
        )
        if len(plan.stamp_ns) == 0:
            raise ExtractError(
                f"{path}: no frame is left after synchronisation ({plan.dropped}). Colour stamps span "
                f"[{color.stamps[0]}, {color.stamps[-1]}] ns, odometry [{index.odom_stamps[0]}, {index.odom_stamps[-1]}] ns, "
                f"depth has {len(index.images['depth'].stamps)} messages: the streams do not overlap in time "
                "(try extract.stamps: receive if header stamps are broken)."
            )
        writer = StoreWriter.attach(job.store_path, "raw")
        group = writer.group(job.name)
        labelled = _write_frames(reader, index, plan, calib, writer, group, config, path)
        _write_streams(writer, group, index, plan)
        gt_frames = None
        if index.gt_stamps is not None:
            gt_frames, _ = interpolate_poses(index.gt_stamps, index.gt_poses, plan.stamp_ns, outside="drop")
            writer.write_array(group, "gt_pose", gt_frames)
        notes = index.warnings + [str(w.message) for w in caught if str(w.message) not in index.warnings]
        summary = RecordingSummary(
            name=job.name,
            bag=str(path),
            frames=len(plan.stamp_ns),
            labelled=labelled,
            colour_messages=len(index.images["color"].stamps),
            dropped=plan.dropped,
            colour_rate_hz=1e9 / period,
            stamp_jitter_ms=float(np.std(np.diff(color.stamps)) / 1e6),
            odometry_coverage=_coverage(color.stamps, index.odom_stamps),
            imu_samples=0 if index.imu is None else len(index.imu["stamp_ns"]),
            has_ground_truth=gt_frames is not None,
            warnings=notes,
        )
        group.attrs.update(_group_attrs(job, index, calib, summary, path))
    return summary


def _coverage(color: NDArray[np.int64], odom: NDArray[np.int64]) -> float:
    span = color[-1] - color[0]
    covered = max(0, min(color[-1], odom[-1]) - max(color[0], odom[0]))
    return float(covered / span) if span > 0 else 1.0


def _write_frames(
    reader, index, plan: FramePlan, calib: Calibration, writer: StoreWriter, group, config: ExtractConfig, path: Path
) -> int:  # noqa: ANN001
    """Decode the planned frames in bag order and write them one shard at a time."""
    n = len(plan.stamp_ns)
    probe_h, probe_w = calib.height, calib.width
    need: dict[str, dict[int, list[int]]] = {"color": {}, "depth": {}, "labels": {}}
    for f in range(n):
        need["color"].setdefault(int(plan.color_ordinal[f]), []).append(f)
        need["depth"].setdefault(int(plan.depth_ordinal[f]), []).append(f)
        if plan.label_ordinal[f] >= 0:
            need["labels"].setdefault(int(plan.label_ordinal[f]), []).append(f)
    role_of = {index.roles[r]: r for r in ("color", "depth", "labels") if r in index.roles}
    ordinal = {r: 0 for r in role_of.values()}
    arrays: dict[str, Any] = {}
    pending: dict[int, dict[str, NDArray[Any]]] = {}
    # Writer threads: compressing shard k (zstd releases the GIL) overlaps reading shard k+1, and the
    # colour and depth arrays of a shard compress on separate cores.
    writes = ThreadPoolExecutor(max_workers=2)
    in_flight: list[list[Future[None]]] = []
    shard = DEFAULT_SHARD_FRAMES
    next_shard = 0
    labelled = 0
    connections = [c for c in reader.connections if c.topic in role_of]
    for conn, _, raw in reader.messages(connections=connections):
        role = role_of[conn.topic]
        k = ordinal[role]
        ordinal[role] += 1
        frames = need[role].get(k)
        if not frames:
            continue
        msg = reader.deserialize(raw, conn.msgtype)
        image = _decode(role, msg, conn.msgtype, config, path, k)
        if not arrays:
            probe_h, probe_w = image.shape[:2]
            if calib.width and (probe_w, probe_h) != (calib.width, calib.height):
                raise ExtractError(
                    f"{path}: images are {probe_w}x{probe_h} but CameraInfo says {calib.width}x{calib.height}."
                )
            calib.width, calib.height = probe_w, probe_h
            arrays = {
                "rgb": writer.create_array(group, "rgb", (n, probe_h, probe_w, 3)),
                "depth": writer.create_array(group, "depth", (n, probe_h, probe_w)),
                "label": writer.create_array(group, "label", (n, probe_h, probe_w), fill_value=UNLABELED),
            }
        if image.shape[:2] != (probe_h, probe_w):
            raise ExtractError(
                f"{path}: {role} message {k} on {conn.topic} is {image.shape[1]}x{image.shape[0]}, but frames are "
                f"{probe_w}x{probe_h}. croptrail needs depth aligned to colour (e.g. /camera/aligned_depth_to_color)."
            )
        for f in frames:
            pending.setdefault(f, {})[role] = image
        while next_shard * shard < n and _shard_ready(pending, next_shard, shard, n, plan):
            frames_of_shard = _take_shard(pending, next_shard, shard, n)
            if len(in_flight) >= 2:  # bound memory: at most two shards waiting for the writers
                _wait(in_flight.pop(0))
            labelled += sum("labels" in f for f in frames_of_shard)
            in_flight.append(_flush(writes, arrays, frames_of_shard, next_shard * shard))
            next_shard += 1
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
    writer.write_array(group, "labeled", labeled)
    writer.write_array(group, "stamp_ns", plan.stamp_ns)
    writer.write_array(group, "wheel_pose", plan.wheel_pose)
    return labelled


def _shard_ready(pending, s: int, shard: int, n: int, plan: FramePlan) -> bool:  # noqa: ANN001
    for f in range(s * shard, min(n, (s + 1) * shard)):
        got = pending.get(f, {})
        if "color" not in got or "depth" not in got or (plan.label_ordinal[f] >= 0 and "labels" not in got):
            return False
    return True


def _take_shard(
    pending: dict[int, dict[str, NDArray[Any]]], s: int, shard: int, n: int
) -> list[dict[str, NDArray[Any]]]:
    return [pending.pop(f) for f in range(s * shard, min(n, (s + 1) * shard))]


def _flush(
    pool: ThreadPoolExecutor, arrays: dict[str, Any], frames: list[dict[str, NDArray[Any]]], lo: int
) -> list[Future[None]]:
    """Write one whole shard of each array (never a read-modify-write of a shard)."""
    hi = lo + len(frames)

    def put(name: str, data: NDArray[Any]) -> None:
        arrays[name][lo:hi] = data

    futures = [
        pool.submit(put, "rgb", np.stack([f["color"] for f in frames])),
        pool.submit(put, "depth", np.stack([f["depth"] for f in frames])),
    ]
    if any("labels" in f for f in frames):
        h, w = frames[0]["depth"].shape
        labels = np.stack([f.get("labels", np.full((h, w), UNLABELED, np.uint8)) for f in frames])
        futures.append(pool.submit(put, "label", labels))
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
        raise ExtractError(f"{path}: label message {k} is {image.dtype} {image.shape}; labels must be mono8 class ids.")
    return image


def _write_streams(writer: StoreWriter, group, index: BagIndex, plan: FramePlan) -> None:  # noqa: ANN001
    writer.write_array(group, "wheel/stamp_ns", index.odom_stamps)
    writer.write_array(group, "wheel/pose", index.odom_poses)
    if index.odom_twist is not None:
        writer.write_array(group, "wheel/twist", index.odom_twist)
    if index.odom_twist_covariance is not None:
        writer.write_array(group, "wheel/twist_covariance", index.odom_twist_covariance)
    if index.imu is not None:
        for name, values in index.imu.items():
            writer.write_array(group, f"imu/{name}", values)


def _group_attrs(
    job: ExtractJob, index: BagIndex, calib: Calibration, summary: RecordingSummary, path: Path
) -> dict[str, Any]:
    return {
        "K": calib.K.tolist(),
        "distortion": calib.distortion.tolist(),
        "image_size": [calib.width, calib.height],
        "T_base_camera": calib.T_base_camera.tolist(),
        "T_base_imu": None if calib.T_base_imu is None else calib.T_base_imu.tolist(),
        "class_names": job.class_names or [],
        "frame_ids": {
            "odom": index.odom_frame,
            "base": job.config.base_frame,
            "camera": calib.camera_frame,
            "imu": index.imu_frame,
        },
        "topics": index.roles,
        "depth_units": "mm",
        "source": {"bag": str(path), "size_bytes": bag_size(path)},
        "summary": {k: v for k, v in summary.__dict__.items() if k not in ("name", "bag")},
    }
