"""Pass 1 of extraction: index one bag without decoding a pixel.

Every small message (camera info, transforms, odometry, ground truth, IMU) is read fully and handed to
the handler of its role (:data:`MESSAGE_HANDLERS`, one small function each); image messages give only
their header stamp. All checks (topics, calibration, extrinsics, stamps, odometry coverage) can then
fail before pass 2 (:mod:`stages.extract.recording`) decodes anything. What the user should know but
that does not stop extraction comes back as notes on the :class:`BagIndex`, as values.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation

from data_schema.geometry import make_pose, read_tum
from stages.extract.bagio import deserialize, is_bz2_compressed, is_ros1, read_header_stamp_ns, read_messages
from stages.extract.config import ExtractConfig
from stages.extract.discovery import assign_roles, how_to_name_topics, missing_roles
from stages.extract.errors import ExtractError
from stages.extract.sync import clean_stamps
from stages.extract.tf import TransformTree, transform_to_matrix, unit_quaternion

#: The roles whose messages are images: pass 1 reads only their stamps.
IMAGE_ROLES = ("color", "depth", "labels", "affected", "robot_mask")


@dataclass(frozen=True)
class ImuSamples:
    """The bag's IMU messages in stamp order: gyro (rad/s) and accelerometer (m/s^2), in the IMU frame."""

    stamp_ns: NDArray[np.int64]
    angular_velocity: NDArray[np.float64]
    linear_acceleration: NDArray[np.float64]


@dataclass
class ImageStream:
    """Header (or receive) stamps of one image topic, in message order."""

    topic: str
    msgtype: str
    stamps: list[int] = field(default_factory=list)


@dataclass
class BagIndex:
    roles: dict[str, str]
    msgtypes: dict[str, str]
    images: dict[str, ImageStream]
    camera_info: Any | None  # the first CameraInfo message, as read (parse_camera_info checks it)
    static_tf: TransformTree
    odom_stamps: NDArray[np.int64]
    odom_poses: NDArray[np.float64]
    odom_twist: NDArray[np.float64] | None
    odom_twist_covariance: NDArray[np.float64] | None  # [n, 6, 6] as published (ROS: all zeros = unknown)
    gt_stamps: NDArray[np.int64] | None
    gt_poses: NDArray[np.float64] | None
    imu: ImuSamples | None
    imu_frame: str | None
    odom_frame: str
    warnings: list[str]  # notes for the user (bz2 bag, no IMU, re-sorted stamps): extraction went on
    color_frame: str = ""  # header frame of the colour images: the camera frame when there is no CameraInfo


# ------------------------------------------------------------------------------------ role handlers


@dataclass
class IndexState:
    """What the role handlers collect while pass 1 walks the bag's small messages."""

    config: ExtractConfig
    camera_info: Any | None = None
    static_tf: TransformTree = field(default_factory=TransformTree)
    dynamic_tf: TransformTree = field(default_factory=TransformTree)
    odom: list[tuple[int, NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=list)
    odom_tf: list[tuple[int, NDArray[np.float64]]] = field(default_factory=list)
    gt: list[tuple[int, NDArray[np.float64]]] = field(default_factory=list)
    imu: list[tuple[int, tuple[float, ...], tuple[float, ...]]] = field(default_factory=list)
    odom_frame: str = "odom"
    imu_frame: str | None = None
    #: messages left out for non-finite values, per stream ("odometry", "ground truth", "IMU"): a note each
    dropped: dict[str, int] = field(default_factory=dict)

    def drop(self, what: str) -> None:
        self.dropped[what] = self.dropped.get(what, 0) + 1


#: (state, message, stamp_ns, receive_ns): ``stamp_ns`` is the header stamp, or the receive time when
#: extract.stamps is "receive" or the message has no header.
MessageHandler = Callable[[IndexState, Any, int, int], None]


def on_camera_info(state: IndexState, msg: Any, stamp_ns: int, receive_ns: int) -> None:
    """The first CameraInfo holds the intrinsics; later ones are repeats."""
    if state.camera_info is None:
        state.camera_info = msg


def on_tf_static(state: IndexState, msg: Any, stamp_ns: int, receive_ns: int) -> None:
    """Static transforms build the tree the extrinsics are looked up in (an unusable one is an ExtractError)."""
    for t in msg.transforms:
        state.static_tf.add(t, "/tf_static")


def on_tf(state: IndexState, msg: Any, stamp_ns: int, receive_ns: int) -> None:
    """Dynamic /tf: transforms to the base frame are odometry (when there is no Odometry topic).

    An unusable odometry transform is an ExtractError; an unusable transform between other frames is left out
    of the tree (nothing is looked up in it but what connects the base and the camera).
    """
    for t in msg.transforms:
        parent = str(t.header.frame_id).lstrip("/")
        if str(t.child_frame_id).lstrip("/") == state.config.base_frame:
            stamp = _stamp(t.header.stamp) if state.config.stamps == "header" else receive_ns
            T = transform_to_matrix(t.transform, f"/tf odometry {parent} -> {state.config.base_frame} at {stamp} ns")
            state.odom_tf.append((stamp, T))
            state.odom_frame = parent
        else:
            with suppress(ExtractError):  # e.g. an arm's uninitialised (zero) quaternion: not croptrail's concern
                state.dynamic_tf.add(t, "/tf")


def on_odom(state: IndexState, msg: Any, stamp_ns: int, receive_ns: int) -> None:
    """nav_msgs/Odometry: pose, body twist and its covariance (a message with a non-finite pose is left out)."""
    T = _pose_matrix(msg.pose.pose)
    if T is None:
        state.drop("odometry")
        return
    state.odom.append((stamp_ns, T, _twist_with_covariance(msg.twist)))
    state.odom_frame = msg.header.frame_id.lstrip("/") or state.odom_frame


def on_ground_truth(state: IndexState, msg: Any, stamp_ns: int, receive_ns: int) -> None:
    """A ground-truth Odometry topic: poses only (a non-finite one is left out)."""
    T = _pose_matrix(msg.pose.pose)
    if T is None:
        state.drop("ground truth")
        return
    state.gt.append((stamp_ns, T))


def on_imu(state: IndexState, msg: Any, stamp_ns: int, receive_ns: int) -> None:
    """sensor_msgs/Imu: gyro and accelerometer, and the IMU's frame for its extrinsics (non-finite: left out)."""
    gyro, accel = _xyz(msg.angular_velocity), _xyz(msg.linear_acceleration)
    if not np.isfinite(gyro + accel).all():
        state.drop("IMU")
        return
    state.imu.append((stamp_ns, gyro, accel))
    state.imu_frame = msg.header.frame_id.lstrip("/")


#: Role -> handler of its messages, in precedence order: a topic given to two roles goes to the first.
MESSAGE_HANDLERS: dict[str, MessageHandler] = {
    "camera_info": on_camera_info,
    "tf_static": on_tf_static,
    "tf": on_tf,
    "odom": on_odom,
    "ground_truth": on_ground_truth,
    "imu": on_imu,
}


def check_intrinsics(values: NDArray[np.float64], what: str, fix: str) -> NDArray[np.float64]:
    """``values`` (9 numbers) as a 3x3 pinhole camera matrix, or an ExtractError starting with ``what``, ending
    with ``fix``: finite, fx > 0, fy > 0, last row 0 0 1 (all zeros: an uncalibrated camera)."""
    if values.size != 9:
        raise ExtractError(f"{what} holds {values.size} values, 9 (3x3) expected. {fix}")
    K = values.reshape(3, 3)
    if not K.any():
        raise ExtractError(f"{what} is all zeros: the camera is uncalibrated. {fix}")
    pinhole = np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0.0, 0.0, 1.0])
    if not pinhole:
        raise ExtractError(
            f"{what} {K.tolist()} is not a pinhole camera matrix (finite values, fx > 0, fy > 0, last row 0 0 1). {fix}"
        )
    return K


@dataclass(frozen=True)
class CameraInfoData:
    """What croptrail takes from a sensor_msgs/CameraInfo: pinhole K, distortion, size (0 x 0: unknown), frame."""

    K: NDArray[np.float64]
    distortion: NDArray[np.float64]
    width: int
    height: int
    frame: str


def parse_camera_info(msg: Any, where: str) -> CameraInfoData:
    """The intrinsics of a CameraInfo (ROS 2 ``k``/``d`` or ROS 1 ``K``/``D``), or an ExtractError saying what is
    wrong with them. ``where`` names the message (bag and topic) in the error."""
    fix = "Publish a calibrated CameraInfo, or give extract.K (3x3) in params and leave the topic out (extract.topics)."
    try:
        k = np.asarray(getattr(msg, "k", getattr(msg, "K", ())), dtype=np.float64).reshape(-1)
        distortion = np.asarray(getattr(msg, "d", getattr(msg, "D", ())), dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ExtractError(f"{where}: CameraInfo K/D are not numbers ({exc}). {fix}") from None
    K = check_intrinsics(k, f"{where}: CameraInfo K", fix)
    if not np.isfinite(distortion).all():
        raise ExtractError(f"{where}: CameraInfo distortion D {distortion.tolist()} is not finite. {fix}")
    width, height = int(msg.width), int(msg.height)
    if width < 0 or height < 0:
        raise ExtractError(f"{where}: CameraInfo size {width}x{height} is negative. {fix}")
    return CameraInfoData(K, distortion, width, height, str(msg.header.frame_id).lstrip("/"))


# ---------------------------------------------------------------------------------------------- pass 1


def index_bag(reader: AnyReader, path: Path, config: ExtractConfig, require_rgbd: bool = True) -> BagIndex:
    """Pass 1. ``require_rgbd=False`` reads the pose/IMU/tf streams of any bag (e.g. a LiDAR robot's)."""
    msgtypes = {c.topic: c.msgtype for c in reader.connections}
    roles = assign_roles(msgtypes, config.topics.model_dump())
    _check_roles(reader, roles, msgtypes, path)
    if require_rgbd:
        _require_rgbd(roles, msgtypes, path, config)
    notes: list[str] = []
    if is_bz2_compressed(reader):
        notes.append(f"{path.name} is bz2-compressed: reading is ~100x slower than lz4 (`rosbag compress --lz4` first)")

    ros1 = is_ros1(reader)
    receive = config.stamps == "receive"
    image_roles = {r: roles[r] for r in IMAGE_ROLES if r in roles}
    images = {r: ImageStream(t, msgtypes[t]) for r, t in image_roles.items()}
    by_topic = {t: r for r, t in image_roles.items()}
    handlers: dict[str, MessageHandler] = {}
    for role, handler in MESSAGE_HANDLERS.items():
        if role in roles:
            handlers.setdefault(roles[role], handler)
    state = IndexState(config)
    color_frame = None
    wanted = set(roles.values())
    connections = [c for c in reader.connections if c.topic in wanted]
    for conn, receive_ns, raw in read_messages(reader, connections, path):
        topic = conn.topic
        if topic in by_topic:
            stamp = receive_ns if receive else read_header_stamp_ns(reader, raw, conn.msgtype, ros1, path)
            images[by_topic[topic]].stamps.append(int(stamp))
            if color_frame is None and by_topic[topic] == "color":  # one full read: its frame_id
                color_frame = str(deserialize(reader, raw, conn.msgtype, path).header.frame_id).lstrip("/")
            continue
        msg = deserialize(reader, raw, conn.msgtype, path)
        stamp = receive_ns if receive or not hasattr(msg, "header") else _stamp(msg.header.stamp)
        on_message = handlers.get(topic)
        if on_message is not None:
            on_message(state, msg, stamp, receive_ns)
    return _finish(state, roles, msgtypes, images, color_frame, notes, path, require_rgbd)


def _finish(
    state: IndexState,
    roles: dict[str, str],
    msgtypes: dict[str, str],
    images: dict[str, ImageStream],
    color_frame: str | None,
    notes: list[str],
    path: Path,
    require_rgbd: bool,
) -> BagIndex:
    """The collected samples as sorted arrays; notes on re-sorted stamps and a missing IMU join ``notes``."""
    config = state.config
    stamp_notes: list[str] = []
    for what, count in state.dropped.items():
        notes.append(f"{path.name}: {count} {what} message(s) with non-finite values were left out")
    odom_cov = None
    odom_twist: NDArray[np.float64] | None
    if "odom" in roles:
        odom_stamps, odom_poses, twist_and_cov = _columns(state.odom, path, "odometry", stamp_notes)
        odom_twist, odom_cov = twist_and_cov[:, :6], twist_and_cov[:, 6:].reshape(-1, 6, 6)
    elif state.odom_tf or require_rgbd:
        odom_stamps, odom_poses, _ = _columns(
            [(s, T, np.zeros(6)) for s, T in state.odom_tf],
            path,
            f"/tf {state.odom_frame} -> {config.base_frame}",
            stamp_notes,
        )
        odom_twist = None
    else:  # a stream-only read of a bag without odometry
        odom_stamps, odom_poses, odom_twist = np.zeros(0, np.int64), np.zeros((0, 4, 4)), None
    gt_stamps = gt_poses = None
    if state.gt:
        gt_stamps, gt_poses, _ = _columns([(s, T, np.zeros(6)) for s, T in state.gt], path, "ground truth", stamp_notes)
    elif config.gt_tum:
        gt_stamps, gt_poses = read_tum(config.gt_tum)
    imu_arrays = None
    if state.imu:
        stamps = np.array([s for s, _, _ in state.imu], dtype=np.int64)
        order = np.argsort(stamps, kind="stable")
        imu_arrays = ImuSamples(
            stamp_ns=stamps[order],
            angular_velocity=np.array([g for _, g, _ in state.imu])[order],
            linear_acceleration=np.array([a for _, _, a in state.imu])[order],
        )
    elif "imu" not in roles:
        notes.append(f"{path.name} has no IMU topic: imu/ is left out")
    return BagIndex(
        roles=roles,
        msgtypes=msgtypes,
        images=images,
        camera_info=state.camera_info,
        static_tf=state.static_tf,
        odom_stamps=odom_stamps,
        odom_poses=odom_poses,
        odom_twist=odom_twist,
        odom_twist_covariance=odom_cov,
        gt_stamps=gt_stamps,
        gt_poses=gt_poses,
        imu=imu_arrays,
        imu_frame=state.imu_frame,
        odom_frame=state.odom_frame,
        warnings=notes + stamp_notes,
        color_frame=color_frame or "",
    )


def _check_roles(reader: AnyReader, roles: dict[str, str], msgtypes: dict[str, str], path: Path) -> None:
    """Every role's topic is in the bag, with a message type the reader can deserialise."""
    for role, topic in roles.items():
        if topic not in msgtypes:
            raise ExtractError(
                f"{path}: topic {topic!r} given for role '{role}' is not in the bag; it has {sorted(msgtypes)}."
            )
    image_roles = [r for r in IMAGE_ROLES if r in roles]
    for k, role in enumerate(image_roles):
        for other in image_roles[k + 1 :]:
            if roles[role] == roles[other]:
                raise ExtractError(
                    f"{path}: topic {roles[role]!r} is given for both '{role}' and '{other}'; each image role needs "
                    f"a topic of its own. Name another for extract.topics.{other} (or extract.topics.{role}), or "
                    "leave the override out."
                )
    known_types = getattr(getattr(reader, "typestore", None), "fielddefs", None)
    for role, topic in roles.items():
        if known_types is not None and msgtypes[topic] not in known_types:
            raise ExtractError(
                f"{path}: topic {topic!r} (role '{role}') has message type {msgtypes[topic]}, whose definition is "
                "neither in the bag nor among the standard ROS 2 types croptrail knows, so it cannot be read. "
                f"Choose another topic for extract.topics.{role}."
            )


def _require_rgbd(roles: dict[str, str], msgtypes: dict[str, str], path: Path, config: ExtractConfig) -> None:
    """Fail before any work when the bag cannot give RGB-D frames with odometry."""
    missing = missing_roles(roles)
    if not missing:
        return
    what = {
        "color": "no color image topic (sensor_msgs/Image or CompressedImage)",
        "depth": "no depth image topic (an image topic with 'depth' in its name)",
        "odom": f"no wheel odometry topic (nav_msgs/Odometry, or /tf odom -> {config.base_frame})",
    }
    image_like = sorted(t for t, m in msgtypes.items() if "Image" in m)
    raise ExtractError(
        f"{path} has {', '.join(what[role] for role in missing)}: extract needs RGB-D frames with odometry. "
        f"Its topics are {sorted(msgtypes)}"
        f"{' (image-like: ' + str(image_like) + ')' if image_like else ''}. " + how_to_name_topics(missing)
    )


def _stamp(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _xyz(v: Any) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def _pose_matrix(pose: Any) -> NDArray[np.float64] | None:
    """The pose as a 4x4 matrix; None when its position is not finite. An unset (zero or non-finite) orientation
    is the identity, as planar odometry drivers that never fill it in mean it."""
    q = pose.orientation
    quat = unit_quaternion(np.array([q.x, q.y, q.z, q.w], dtype=np.float64))
    if quat is None:
        quat = np.array([0.0, 0.0, 0.0, 1.0])
    position = np.array(_xyz(pose.position))
    if not np.isfinite(position).all():
        return None
    return make_pose(Rotation.from_quat(quat).as_matrix(), position)


def _twist(twist: Any) -> NDArray[np.float64]:
    return np.array([*_xyz(twist.linear), *_xyz(twist.angular)])


def _twist_with_covariance(twist: Any) -> NDArray[np.float64]:
    """(vx, vy, vz, wx, wy, wz) then the 36 entries of the row-major twist covariance, as published."""
    cov = np.asarray(twist.covariance, dtype=np.float64).reshape(-1)
    if cov.size != 36:
        cov = np.full(36, np.nan)
    return np.concatenate([_twist(twist.twist), cov])


def _columns(
    samples: list[tuple[int, NDArray[np.float64], NDArray[np.float64]]], path: Path, what: str, notes: list[str]
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Stamps, poses and extra columns of a pose stream, sorted and de-duplicated (a note says when)."""
    if not samples:
        raise ExtractError(
            f"{path}: the {what} topic holds no messages; croptrail needs wheel odometry at camera stamps."
        )
    stamps = np.array([s for s, _, _ in samples], dtype=np.int64)
    clean = clean_stamps(stamps)
    if clean.duplicates or clean.reordered:
        notes.append(
            f"{path.name}: {what} stamps were out of order or duplicated; sorted, {clean.duplicates} duplicates dropped"
        )
    poses = np.stack([samples[i][1] for i in clean.ordinals])
    twist = np.stack([samples[i][2] for i in clean.ordinals])
    return clean.stamps, poses, twist
