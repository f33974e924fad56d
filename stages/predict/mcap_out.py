"""The ``--mcap`` output of ``croptrail predict``: label maps, an overlay and the camera info as ROS 2 messages.

Foxglove (and ``ros2 bag play``) open the file beside the source bag: every message is stamped with its source
frame's stamp (header stamp = log time = publish time), so the two line up on one timeline. Per frame, under
``topic_prefix`` (default ``/croptrail``):

| topic | type | what |
|---|---|---|
| ``<prefix>/label`` | sensor_msgs/msg/Image mono8 | class ids (0 .. K-1, the model's class list) |
| ``<prefix>/overlay`` | sensor_msgs/msg/CompressedImage jpeg | the colourised label blended over the RGB frame |
| ``<prefix>/confidence`` | sensor_msgs/msg/Image mono8 | the max softmax, quantised (255 = 1.0) |
| ``<prefix>/camera_info`` | sensor_msgs/msg/CameraInfo | K, D and size of the images above |

All four are at the label map's size (the network's input size, or whatever size the caller predicts at); an
RGB frame of another size (the camera's) is area-resized to it for the overlay, and K is scaled from the camera's
size to it (pixel centres at integer coordinates: ``c' = (c + 0.5) s - 0.5``), so the camera info describes the
images it is published with. The class names and palette go in the file's metadata record ``croptrail``.

Messages are serialised to CDR by rosbags' ROS 2 (humble) typestore and written with the ``mcap`` writer
(profile ``ros2``, schemas ``ros2msg`` with their full definitions, zstd chunks), which is what rosbags' and
Foxglove's readers expect. The file is written under a hidden temporary name and renamed when
:meth:`OverlayMcapWriter.close` finishes it; when the ``with`` block raises, the temporary is removed and an
earlier file at ``path`` is left as it was.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import IO, Any

import cv2
import numpy as np
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray
from rosbags.typesys import Stores, get_typestore

from data_schema.camera import Camera
from stages.predict.overlay import FileWriter, OverlayError, check_colours, check_frame, overlay, resize

JPEG_QUALITY = 90
_TYPES = {
    "label": "sensor_msgs/msg/Image",
    "overlay": "sensor_msgs/msg/CompressedImage",
    "confidence": "sensor_msgs/msg/Image",
    "camera_info": "sensor_msgs/msg/CameraInfo",
}


def scaled_intrinsics(camera: Camera, width: int, height: int) -> NDArray[np.float64]:
    """K of ``camera`` for its image resampled to ``width x height`` (pixel centres at integer coordinates)."""
    sx, sy = width / camera.width, height / camera.height
    K = np.array(camera.K, dtype=np.float64).copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (camera.K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (camera.K[1, 2] + 0.5) * sy - 0.5
    return K


class OverlayMcapWriter(FileWriter):
    """Writes one MCAP of predictions, frame by frame: ``with OverlayMcapWriter(...) as w: w.add(stamp, rgb, ...)``.

    ``camera`` is the recording's (full-resolution K and size); ``class_names`` the model's class list;
    ``colours`` an optional uint8 ``[K, 3]`` RGB palette (default: :func:`stages.predict.overlay.default_colours`).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        camera: Camera,
        class_names: Sequence[str],
        colours: NDArray[np.uint8] | None = None,
        frame_id: str = "camera_color_optical_frame",
        topic_prefix: str = "/croptrail",
    ) -> None:
        where = f"MCAP output {path}"
        if camera.width < 1 or camera.height < 1:
            raise OverlayError(f"{where}: the camera's size {camera.width}x{camera.height} is not an image size.")
        if not topic_prefix.startswith("/") or topic_prefix.endswith("/"):
            raise OverlayError(f"{where}: topic_prefix must start and not end with '/', got {topic_prefix!r}.")
        self.camera = camera
        self.class_names = list(class_names)
        self.colours = check_colours(self.class_names, colours, where)
        self.frame_id = frame_id
        self.topic_prefix = topic_prefix
        self._typestore = get_typestore(Stores.ROS2_HUMBLE)
        self._types = self._typestore.types
        self._sequence = dict.fromkeys(_TYPES, 0)
        super().__init__(path, where)
        try:
            self._stream: IO[bytes] = open(self._tmp, "wb")  # noqa: SIM115 (held open until close/abort)
            self._writer = Writer(self._stream, compression=CompressionType.ZSTD)
            self._writer.start(profile="ros2", library="croptrail predict")
            self._channels = self._register_channels()
            self._writer.add_metadata(
                "croptrail",
                {"class_names": json.dumps(self.class_names), "colours": json.dumps(self.colours.tolist())},
            )
        except BaseException:
            self.abort()
            raise

    def _register_channels(self) -> dict[str, int]:
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for key, msgtype in _TYPES.items():
            if msgtype not in schemas:
                msgdef, _ = self._typestore.generate_msgdef(msgtype, ros_version=2)
                schemas[msgtype] = self._writer.register_schema(msgtype, "ros2msg", msgdef.encode())
            channels[key] = self._writer.register_channel(
                f"{self.topic_prefix}/{key}", message_encoding="cdr", schema_id=schemas[msgtype]
            )
        return channels

    # ------------------------------------------------------------------------------------------------ messages
    def _header(self, stamp_ns: int) -> Any:
        stamp = self._types["builtin_interfaces/msg/Time"](
            sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)
        )
        return self._types["std_msgs/msg/Header"](stamp=stamp, frame_id=self.frame_id)

    def _mono8(self, stamp_ns: int, image: NDArray[np.uint8]) -> Any:
        image = np.ascontiguousarray(image)
        height, width = image.shape
        return self._types["sensor_msgs/msg/Image"](
            header=self._header(stamp_ns),
            height=height,
            width=width,
            encoding="mono8",
            is_bigendian=0,
            step=width,
            data=image.reshape(-1),
        )

    def _jpeg(self, stamp_ns: int, rgb: NDArray[np.uint8]) -> Any:
        ok, payload = cv2.imencode(
            ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
        )
        if not ok:  # OpenCV reports no reason
            raise OverlayError(f"{self._where}: OpenCV could not encode the overlay of frame {self.count} as JPEG.")
        return self._types["sensor_msgs/msg/CompressedImage"](
            header=self._header(stamp_ns), format="jpeg", data=np.asarray(payload, dtype=np.uint8).reshape(-1)
        )

    def _camera_info(self, stamp_ns: int, width: int, height: int) -> Any:
        K = scaled_intrinsics(self.camera, width, height)
        P = np.zeros((3, 4))
        P[:, :3] = K
        D = np.asarray(self.camera.distortion, dtype=np.float64).reshape(-1)
        model = "rational_polynomial" if D.size == 8 else "plumb_bob"
        if D.size == 0:
            D = np.zeros(5)
        roi = self._types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        return self._types["sensor_msgs/msg/CameraInfo"](
            header=self._header(stamp_ns),
            height=height,
            width=width,
            distortion_model=model,
            d=D,
            k=K.reshape(-1),
            r=np.eye(3).reshape(-1),
            p=P.reshape(-1),
            binning_x=0,
            binning_y=0,
            roi=roi,
        )

    def _write(self, key: str, stamp_ns: int, msg: Any) -> None:
        data = self._typestore.serialize_cdr(msg, _TYPES[key])
        self._writer.add_message(
            self._channels[key],
            log_time=stamp_ns,
            data=bytes(data),
            publish_time=stamp_ns,
            sequence=self._sequence[key],
        )
        self._sequence[key] += 1

    # --------------------------------------------------------------------------------------------------- API
    def add(
        self, stamp_ns: int, rgb: NDArray[np.uint8], label: NDArray[np.uint8], confidence: NDArray[np.uint8]
    ) -> None:
        """One frame: its source stamp (ns), RGB ``[H, W, 3]`` (any size), label and confidence ``[h, w]`` uint8."""
        self._check_open()
        where = f"{self._where}, frame {self.count}"
        if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, int | np.integer) or stamp_ns < 0:
            raise OverlayError(f"{where}: stamp_ns must be a non-negative integer (ns), got {stamp_ns!r}.")
        rgb, label, confidence = check_frame(rgb, label, confidence, len(self.class_names), where)
        stamp = int(stamp_ns)
        height, width = label.shape
        self._write("label", stamp, self._mono8(stamp, label))
        self._write("overlay", stamp, self._jpeg(stamp, overlay(resize(rgb, width, height), label, self.colours)))
        self._write("confidence", stamp, self._mono8(stamp, confidence))
        self._write("camera_info", stamp, self._camera_info(stamp, width, height))
        self.count += 1

    def _finish(self) -> None:
        self._writer.finish()
        self._stream.close()

    def _discard(self) -> None:
        if hasattr(self, "_stream"):
            self._stream.close()
