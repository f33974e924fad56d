"""Write ROS messages into real bags with rosbags: ROS1 ``.bag``, ROS2 MCAP or ROS2 sqlite3.

The simulator builds messages through :class:`RosMessages`, which hides the few differences between
ROS1 and ROS2 definitions (ROS1 ``Header.seq``, ``CameraInfo.D/K/R/P`` vs ``d/k/r/p``; ROS1's noetic
typestore lacks ``tf2_msgs/TFMessage``), so the rest of the simulator writes one message stream.
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

from stages.simulate.config import BagFormat

SUFFIX = {"ros1": ".bag", "mcap": "", "sqlite3": ""}

_LATCHED_QOS = Qos(
    QosHistory.KEEP_LAST,
    1,
    QosReliability.RELIABLE,
    QosDurability.TRANSIENT_LOCAL,
    QosTime(0, 0),
    QosTime(0, 0),
    QosLiveliness.AUTOMATIC,
    QosTime(0, 0),
    False,
)


def bag_path(out_dir: Path, name: str, fmt: BagFormat) -> Path:
    """ROS1 bags are files, ROS2 bags are folders (metadata.yaml + storage file)."""
    return out_dir / f"{name}{SUFFIX[fmt]}"


class RosMessages:
    """Message constructors for one ROS generation."""

    def __init__(self, fmt: BagFormat):
        self.ros1 = fmt == "ros1"
        self.typestore = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.typestore.types:
            self.typestore.register(
                get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
            )
        self._types = self.typestore.types
        self._seq: dict[str, int] = {}

    def _t(self, name: str) -> Any:
        return self._types[name]

    def stamp(self, stamp_ns: int) -> Any:
        return self._t("builtin_interfaces/msg/Time")(
            sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)
        )

    def header(self, stamp_ns: int, frame_id: str, publisher: str | None = None) -> Any:
        """A header; ROS1's ``seq`` counts per publisher (by default the frame: the camera driver's topics share
        one count), so a topic added to a recording leaves the others' headers as they were."""
        Header = self._t("std_msgs/msg/Header")
        if self.ros1:
            key = publisher or frame_id
            seq = self._seq.get(key, 0)
            self._seq[key] = seq + 1
            return Header(seq=seq, stamp=self.stamp(stamp_ns), frame_id=frame_id)
        return Header(stamp=self.stamp(stamp_ns), frame_id=frame_id)

    def image(
        self, stamp_ns: int, frame_id: str, array: NDArray[Any], encoding: str, publisher: str | None = None
    ) -> Any:
        array = np.ascontiguousarray(array)
        height, width = array.shape[:2]
        step = array.strides[0]
        return self._t("sensor_msgs/msg/Image")(
            header=self.header(stamp_ns, frame_id, publisher),
            height=height,
            width=width,
            encoding=encoding,
            is_bigendian=0,
            step=step,
            data=array.reshape(-1).view(np.uint8),
        )

    def compressed_image(self, stamp_ns: int, frame_id: str, payload: bytes, fmt: str) -> Any:
        return self._t("sensor_msgs/msg/CompressedImage")(
            header=self.header(stamp_ns, frame_id), format=fmt, data=np.frombuffer(payload, dtype=np.uint8)
        )

    def camera_info(self, stamp_ns: int, frame_id: str, K: NDArray[np.float64], width: int, height: int) -> Any:
        P = np.zeros((3, 4))
        P[:, :3] = K
        fields = {"D": np.zeros(5), "K": K.reshape(-1), "R": np.eye(3).reshape(-1), "P": P.reshape(-1)}
        if not self.ros1:
            fields = {k.lower(): v for k, v in fields.items()}
        roi = self._t("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return self._t("sensor_msgs/msg/CameraInfo")(
            header=self.header(stamp_ns, frame_id),
            height=height,
            width=width,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **fields,
        )

    def _vector(self, xyz: NDArray[np.float64]) -> Any:
        return self._t("geometry_msgs/msg/Vector3")(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))

    def _quaternion(self, R: NDArray[np.float64]) -> Any:
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        return self._t("geometry_msgs/msg/Quaternion")(x=float(x), y=float(y), z=float(z), w=float(w))

    def transform_stamped(self, stamp_ns: int, parent: str, child: str, T: NDArray[np.float64]) -> Any:
        transform = self._t("geometry_msgs/msg/Transform")(
            translation=self._vector(T[:3, 3]), rotation=self._quaternion(T[:3, :3])
        )
        return self._t("geometry_msgs/msg/TransformStamped")(
            header=self.header(stamp_ns, parent), child_frame_id=child, transform=transform
        )

    def tf_message(self, transforms: list[Any]) -> Any:
        return self._t("tf2_msgs/msg/TFMessage")(transforms=transforms)

    def odometry(
        self,
        stamp_ns: int,
        frame_id: str,
        child: str,
        T: NDArray[np.float64],
        twist: NDArray[np.float64],
        pose_covariance: NDArray[np.float64],
        twist_covariance: NDArray[np.float64],
    ) -> Any:
        point = self._t("geometry_msgs/msg/Point")(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3]))
        pose = self._t("geometry_msgs/msg/Pose")(position=point, orientation=self._quaternion(T[:3, :3]))
        tw = self._t("geometry_msgs/msg/Twist")(linear=self._vector(twist[:3]), angular=self._vector(twist[3:]))
        return self._t("nav_msgs/msg/Odometry")(
            header=self.header(stamp_ns, frame_id),
            child_frame_id=child,
            pose=self._t("geometry_msgs/msg/PoseWithCovariance")(pose=pose, covariance=pose_covariance.reshape(-1)),
            twist=self._t("geometry_msgs/msg/TwistWithCovariance")(twist=tw, covariance=twist_covariance.reshape(-1)),
        )

    def imu(
        self,
        stamp_ns: int,
        frame_id: str,
        gyro: NDArray[np.float64],
        accel: NDArray[np.float64],
        gyro_var: float,
        accel_var: float,
    ) -> Any:
        no_orientation = np.zeros(9)
        no_orientation[0] = -1.0  # REP-145: orientation not provided
        return self._t("sensor_msgs/msg/Imu")(
            header=self.header(stamp_ns, frame_id),
            orientation=self._t("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=no_orientation,
            angular_velocity=self._vector(gyro),
            angular_velocity_covariance=(np.eye(3) * gyro_var).reshape(-1),
            linear_acceleration=self._vector(accel),
            linear_acceleration_covariance=(np.eye(3) * accel_var).reshape(-1),
        )


class BagWriter:
    """One bag being written; ``write(topic, receive_ns, msg)`` serialises with the right codec."""

    def __init__(self, path: Path, fmt: BagFormat, messages: RosMessages):
        self.path = path
        self.messages = messages
        self._ros1 = fmt == "ros1"
        if self._ros1:
            self._writer: Any = Ros1Writer(path)
        else:
            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = Ros2Writer(path, version=9, storage_plugin=plugin)
        self._connections: dict[str, Any] = {}
        self._types: dict[str, str] = {}

    def __enter__(self) -> BagWriter:
        self._writer.open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._writer.close()

    def add_topic(self, topic: str, msgtype: str, latched: bool = False) -> None:
        ts = self.messages.typestore
        if self._ros1:
            conn = self._writer.add_connection(topic, msgtype, typestore=ts, latching=1 if latched else None)
        else:
            qos = [_LATCHED_QOS] if latched else []
            conn = self._writer.add_connection(topic, msgtype, typestore=ts, offered_qos_profiles=qos)
        self._connections[topic] = conn
        self._types[topic] = msgtype

    def write(self, topic: str, receive_ns: int, msg: Any) -> None:
        ts = self.messages.typestore
        msgtype = self._types[topic]
        data = ts.serialize_ros1(msg, msgtype) if self._ros1 else ts.serialize_cdr(msg, msgtype)
        self._writer.write(self._connections[topic], int(receive_ns), data)
