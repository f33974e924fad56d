"""Hostile input for extract's decoders and parsers: every input gives a valid result or a CroptrailError.

One :class:`Family` per entry point that reads bytes or fields a recording controls: raw ``sensor_msgs/Image``
(every encoding), JPEG/PNG ``CompressedImage``, compressedDepth PNG and RVL payloads, the RVL codec, CameraInfo,
/tf and /tf_static, serialised messages as a bag hands them over (deserialised by rosbags, then handled), and
the published layout's files (COCO json, image-set yaml, params.yaml, odometry CSV, image files). Inputs are
random bytes and valid inputs mutated: bytes flipped, inserted, deleted, overwritten and truncated, 32-bit sizes
written into headers, fields changed (width/height/step/encoding/byte order, NaN/inf/zero/huge numbers, empty
arrays, JSON/YAML nodes replaced or removed).

The suite runs :data:`EXAMPLES` inputs per family (derandomised, no example database: CI sees the same inputs);
``benchmarks/fuzz_decoders.py`` runs the same families for >= 10 000 inputs each and prints the counts.
"""

from __future__ import annotations

import functools
import json
import math
import os
import struct
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore
from test_extract_layout import E, K

from data_schema.errors import CroptrailError
from stages.extract import ExtractConfig
from stages.extract import run as extract
from stages.extract.bagio import deserialize, read_header_stamp_ns
from stages.extract.decode import (
    COMPRESSED_DEPTH_PNG_FORMAT,
    COMPRESSED_DEPTH_RVL_FORMAT,
    decode_any,
    encode_compressed_depth_png,
    encode_compressed_depth_rvl,
)
from stages.extract.index import MESSAGE_HANDLERS, IndexState, parse_camera_info
from stages.extract.layout import _read_depth, _read_rgb, read_coco, read_csv_poses, read_recording_params
from stages.extract.recording import _decode
from stages.extract.rvl import decode_rvl, encode_rvl

TS = get_typestore(Stores.ROS2_HUMBLE)
IMAGE, COMPRESSED = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"
EXAMPLES = int(os.environ.get("CROPTRAIL_FUZZ_EXAMPLES", "200"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)
ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "16UC1", "32FC1")
BYTES_PER_PIXEL = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "mono16": 2, "16UC1": 2, "32FC1": 4}
#: Sizes a corrupt header may state: zero, one, around 2**16 and 2**31, the uint32 maximum, 10^5 x 10^5.
SIZES = st.sampled_from([0, 1, 2, 3, 255, 65535, 65536, 100_000, 2**31 - 1, 2**31, 2**32 - 1]) | st.integers(
    0, 2**32 - 1
)
ODD_FLOATS = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, -1.0, 1e-300, 1e300, 5e-324])
FLOATS = ODD_FLOATS | st.floats(-1e4, 1e4, allow_nan=False)


@dataclass(frozen=True)
class Family:
    """One entry point under fuzzing: a strategy drawing its inputs and the call that feeds one to croptrail."""

    name: str
    inputs: st.SearchStrategy[Any]
    target: Callable[[Any], object]


def outcome(family: Family, value: Any) -> str:
    """'ok' or 'refused' (a CroptrailError); any other exception propagates: that is a croptrail bug."""
    try:
        family.target(value)
    except CroptrailError as exc:
        assert str(exc).strip(), f"{family.name}: a CroptrailError without a message"
        return "refused"
    return "ok"


# ------------------------------------------------------------------------------------------- byte mutations


@st.composite
def mutated(draw: st.DrawFn, bases: st.SearchStrategy[bytes]) -> bytes:
    """Random bytes (1 in 8), or a valid payload with one to four byte-level mutations."""
    if draw(st.integers(0, 7)) == 0:
        return draw(st.binary(max_size=256))
    data = bytearray(draw(bases))
    for _ in range(draw(st.integers(1, 4))):
        n = len(data)
        op = draw(st.sampled_from(["flip", "truncate", "insert", "delete", "overwrite", "u32"]))
        at = draw(st.integers(0, max(n - 1, 0)))
        if op == "flip" and n:
            data[at] ^= draw(st.integers(1, 255))
        elif op == "truncate":
            del data[draw(st.integers(0, n)) :]
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del data[at : at + draw(st.integers(1, 64))]
        elif op == "overwrite":
            patch = draw(st.binary(min_size=1, max_size=8))
            data[at : at + len(patch)] = patch
        elif op == "u32":  # a size field: near the start of a header, either byte order
            at = draw(st.integers(0, min(n, 40)))
            data[at : at + 4] = struct.pack(draw(st.sampled_from(["<I", ">I"])), draw(SIZES))
    return bytes(data)


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def _jpeg(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".jpg", image)
    assert ok
    return data.tobytes()


@functools.cache
def _pictures() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    depth = rng.integers(300, 4000, (6, 8), dtype=np.uint16)
    depth[rng.random((6, 8)) < 0.3] = 0
    return {
        "rgb": rng.integers(0, 256, (6, 8, 3), dtype=np.uint8),
        "grey": rng.integers(0, 256, (6, 8), dtype=np.uint8),
        "rgba": rng.integers(0, 256, (6, 8, 4), dtype=np.uint8),
        "depth": depth,
    }


@functools.cache
def _compressed_bases() -> tuple[bytes, ...]:
    p = _pictures()
    return (_png(p["rgb"]), _png(p["grey"]), _png(p["rgba"]), _png(p["depth"]), _jpeg(p["rgb"]), _jpeg(p["grey"]))


@functools.cache
def _depth_bases() -> dict[str, tuple[bytes, ...]]:
    depth = _pictures()["depth"]
    return {
        "png": (encode_compressed_depth_png(depth), encode_compressed_depth_png(np.zeros((2, 3), np.uint16))),
        "rvl": (encode_compressed_depth_rvl(depth), encode_compressed_depth_rvl(np.full((1, 5), 7, np.uint16))),
    }


def _header() -> Any:
    stamp = TS.types["builtin_interfaces/msg/Time"](sec=12, nanosec=500_000_000)
    return TS.types["std_msgs/msg/Header"](stamp=stamp, frame_id="camera_color_optical_frame")


def _payload(data: bytes) -> np.ndarray:
    return np.frombuffer(data, np.uint8).copy()


CONFIGS = st.sampled_from([ExtractConfig(), ExtractConfig(depth_scale=5000.0), ExtractConfig(depth_scale=1.0)])
ROLES = st.sampled_from(["color", "depth", "labels"])


def _decode_as(role: str, msg: Any, msgtype: str, config: ExtractConfig) -> object:
    """What pass 2 of extract does with one image message of a role (colour, depth, labels)."""
    return _decode(role, msg, msgtype, config, Path("fuzz.bag"), 0)


# ------------------------------------------------------------------------------------------ image families


@st.composite
def raw_images(draw: st.DrawFn) -> tuple[str, Any, ExtractConfig]:
    encoding = draw(st.sampled_from(ENCODINGS) | st.sampled_from(["RGB8", " mono8", "yuv422", "8UC3", "", "16uc1"]))
    height, width = draw(st.integers(0, 6)), draw(st.integers(0, 6))
    pad = draw(st.integers(0, 5))
    step = width * BYTES_PER_PIXEL.get(encoding, 1) + pad
    data = draw(st.binary(min_size=height * step, max_size=height * step))
    fields = {"height": height, "width": width, "step": step, "is_bigendian": draw(st.sampled_from([0, 1]))}
    for name in draw(st.sets(st.sampled_from(["height", "width", "step", "is_bigendian", "data"]))):
        if name == "is_bigendian":
            fields[name] = draw(st.integers(0, 255))
        elif name == "data":
            data = draw(mutated(st.just(data)))
        else:
            fields[name] = draw(SIZES)
    msg = TS.types[IMAGE](header=_header(), encoding=encoding, data=_payload(data), **fields)
    return draw(ROLES), msg, draw(CONFIGS)


FORMATS = st.sampled_from(["jpeg", "png", "rgb8; jpeg compressed bgr8", "bgr8; png compressed rgb8", "", "tiff"])
DEPTH_FORMATS = st.sampled_from(
    [
        COMPRESSED_DEPTH_PNG_FORMAT,
        COMPRESSED_DEPTH_RVL_FORMAT,
        "32FC1; compressedDepth png",
        "32FC1; compressedDepth rvl",
        "compressedDepth",
        "16UC1; compressedDepth jpeg",
        "8UC1; compressedDepth png",
    ]
)


@st.composite
def compressed_images(draw: st.DrawFn) -> tuple[str, Any, ExtractConfig]:
    data = draw(mutated(st.sampled_from(_compressed_bases())))
    fmt = draw(FORMATS | st.text(max_size=24))
    msg = TS.types[COMPRESSED](header=_header(), format=fmt, data=_payload(data))
    return draw(ROLES), msg, draw(CONFIGS)


def _depth_header(draw: st.DrawFn, data: bytes) -> bytes:
    """Maybe rewrite the 12-byte header: compressionFormat and the two quantisation floats (NaN/inf included)."""
    if len(data) < 12 or not draw(st.booleans()):
        return data
    with np.errstate(over="ignore"):  # 1e300 becomes inf in float32, as a corrupt header may hold
        quant = np.array([draw(FLOATS), draw(FLOATS)], dtype="<f4")
    head = struct.pack("<i", draw(st.integers(-(2**31), 2**31 - 1))) + quant.tobytes()
    return head + data[12:]


@st.composite
def compressed_depth(draw: st.DrawFn, codec: str) -> tuple[str, Any, ExtractConfig]:
    data = _depth_header(draw, draw(mutated(st.sampled_from(_depth_bases()[codec]))))
    fmt = draw(st.just(COMPRESSED_DEPTH_PNG_FORMAT if codec == "png" else COMPRESSED_DEPTH_RVL_FORMAT) | DEPTH_FORMATS)
    msg = TS.types[COMPRESSED](header=_header(), format=fmt, data=_payload(data))
    return draw(st.just("depth") | ROLES), msg, draw(CONFIGS)


def _decode_message(value: tuple[str, Any, ExtractConfig]) -> None:
    role, msg, config = value
    msgtype = IMAGE if hasattr(msg, "encoding") else COMPRESSED
    _decode_as(role, msg, msgtype, config)
    decode_any(msg, msgtype)


@functools.cache
def _rvl_bases() -> tuple[bytes, ...]:
    rng = np.random.default_rng(1)
    noisy = rng.integers(0, 3, (5, 7)).astype(np.uint16) * 900
    return (encode_rvl(_pictures()["depth"]), encode_rvl(noisy), encode_rvl(np.full((3, 3), 65535, np.uint16)))


# ------------------------------------------------------------------------------------ CameraInfo and /tf


@st.composite
def camera_infos(draw: st.DrawFn) -> Any:
    k = [500.0, 0.0, 31.5, 0.0, 500.0, 23.5, 0.0, 0.0, 1.0]
    for i in draw(st.sets(st.integers(0, 8), max_size=4)):
        k[i] = draw(FLOATS)
    d = draw(st.lists(FLOATS, max_size=14) | st.just([0.0] * 5))
    if draw(st.booleans()):  # a typed ROS 2 message, as rosbags deserialises it
        roi = TS.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return TS.types["sensor_msgs/msg/CameraInfo"](
            header=_header(),
            height=draw(SIZES),
            width=draw(SIZES),
            distortion_model=draw(st.sampled_from(["plumb_bob", "rational_polynomial", ""])),
            d=np.array(d, dtype=np.float64),
            k=np.array(k, dtype=np.float64),
            r=np.eye(3).reshape(-1),
            p=np.zeros(12),
            binning_x=0,
            binning_y=0,
            roi=roi,
        )
    # a ROS 1 style stand-in (K, D) with arrays of any length, as a hand-made or converted bag may carry
    return SimpleNamespace(
        header=SimpleNamespace(frame_id="/camera", stamp=SimpleNamespace(sec=0, nanosec=0)),
        K=draw(st.lists(FLOATS, max_size=12) | st.just(k)),
        D=d,
        width=draw(st.integers(-5, 2**32 - 1)),
        height=draw(st.integers(-5, 2**32 - 1)),
    )


FRAMES = st.sampled_from(["base_link", "/base_link", "camera_link", "camera_color_optical_frame", "odom", "", "/"])


@st.composite
def transform(draw: st.DrawFn) -> Any:
    t = TS.types
    translation = t["geometry_msgs/msg/Vector3"](x=draw(FLOATS), y=draw(FLOATS), z=draw(FLOATS))
    q = draw(st.sampled_from([(0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 0.0)]) | st.tuples(*[FLOATS] * 4))
    rotation = t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])
    stamp = t["builtin_interfaces/msg/Time"](sec=draw(st.integers(-(2**31), 2**31 - 1)), nanosec=draw(SIZES))
    return t["geometry_msgs/msg/TransformStamped"](
        header=t["std_msgs/msg/Header"](stamp=stamp, frame_id=draw(FRAMES)),
        child_frame_id=draw(FRAMES),
        transform=t["geometry_msgs/msg/Transform"](translation=translation, rotation=rotation),
    )


def tf_messages() -> st.SearchStrategy[tuple[bool, Any]]:
    return st.tuples(st.booleans(), st.builds(TS.types["tf2_msgs/msg/TFMessage"], transforms=st.lists(transform())))


def _handle_tf(value: tuple[bool, Any]) -> None:
    static, msg = value
    state = IndexState(ExtractConfig())
    (MESSAGE_HANDLERS["tf_static"] if static else MESSAGE_HANDLERS["tf"])(state, msg, 0, 0)
    state.static_tf.lookup("base_link", "camera_color_optical_frame")


# ---------------------------------------------------------------------- serialised messages, as from a bag


class _Reader:
    """The one reader call pass 1 and 2 make on a message's bytes (rosbags' CDR deserialiser)."""

    @staticmethod
    def deserialize(raw: bytes, msgtype: str) -> Any:
        return TS.deserialize_cdr(raw, msgtype)


def _vector(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Any:
    return TS.types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)


@functools.cache
def _serialised() -> tuple[tuple[str, str, bytes], ...]:
    """(role, msgtype, CDR bytes) of one valid message per role croptrail reads."""
    t, p = TS.types, _pictures()
    rgb = p["rgb"]
    image = t[IMAGE](header=_header(), height=6, width=8, encoding="rgb8", is_bigendian=0, step=24, data=rgb.ravel())
    depth = t[COMPRESSED](
        header=_header(), format=COMPRESSED_DEPTH_RVL_FORMAT, data=_payload(encode_compressed_depth_rvl(p["depth"]))
    )
    quaternion = t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=0.0), orientation=quaternion
    )
    odom = t["nav_msgs/msg/Odometry"](
        header=_header(),
        child_frame_id="base_link",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=_vector(0.4), angular=_vector(z=0.1)),
            covariance=np.eye(6).ravel(),
        ),
    )
    imu = t["sensor_msgs/msg/Imu"](
        header=_header(),
        orientation=quaternion,
        orientation_covariance=np.zeros(9),
        angular_velocity=_vector(z=0.1),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=_vector(z=9.8),
        linear_acceleration_covariance=np.zeros(9),
    )
    stamped = t["geometry_msgs/msg/TransformStamped"](
        header=t["std_msgs/msg/Header"](stamp=_header().stamp, frame_id="base_link"),
        child_frame_id="camera_color_optical_frame",
        transform=t["geometry_msgs/msg/Transform"](translation=_vector(0.3, 0.0, 0.9), rotation=quaternion),
    )
    roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    camera_info = t["sensor_msgs/msg/CameraInfo"](
        header=_header(),
        height=6,
        width=8,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.array([50.0, 0, 3.5, 0, 50.0, 2.5, 0, 0, 1]),
        r=np.eye(3).ravel(),
        p=np.zeros(12),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )
    messages = [
        ("color", IMAGE, image),
        ("depth", COMPRESSED, depth),
        ("camera_info", "sensor_msgs/msg/CameraInfo", camera_info),
        ("odom", "nav_msgs/msg/Odometry", odom),
        ("ground_truth", "nav_msgs/msg/Odometry", odom),
        ("imu", "sensor_msgs/msg/Imu", imu),
        ("tf_static", "tf2_msgs/msg/TFMessage", t["tf2_msgs/msg/TFMessage"](transforms=[stamped])),
        ("tf", "tf2_msgs/msg/TFMessage", t["tf2_msgs/msg/TFMessage"](transforms=[stamped])),
    ]
    return tuple((role, msgtype, bytes(TS.serialize_cdr(msg, msgtype))) for role, msgtype, msg in messages)


@st.composite
def serialised_messages(draw: st.DrawFn) -> tuple[str, str, bytes]:
    role, msgtype, raw = draw(st.sampled_from(_serialised()))
    return role, msgtype, draw(mutated(st.just(raw)))


def _read_serialised(value: tuple[str, str, bytes]) -> None:
    """Pass 1 (header stamp, handler) and pass 2 (decode) on one message's bytes, as extract reads a bag."""
    role, msgtype, raw = value
    path = Path("fuzz.bag")
    if role in ("color", "depth"):
        read_header_stamp_ns(_Reader(), raw, msgtype, False, path)  # type: ignore[arg-type]  # one AnyReader call
    msg = deserialize(_Reader(), raw, msgtype, path)  # type: ignore[arg-type]  # the one AnyReader call used
    if role in ("color", "depth"):
        _decode_as(role, msg, msgtype, ExtractConfig())
    elif role == "camera_info":
        parse_camera_info(msg, "fuzz.bag /camera_info")
    else:
        state = IndexState(ExtractConfig())
        MESSAGE_HANDLERS[role](state, msg, 0, 0)


# --------------------------------------------------------------------------------- the published layout

STAMPS = ["1587473227.000000", "1587473227.066667", "1587473227.133333"]
#: The valid layout files the mutations start from (the SB20 shape of tests/test_extract_layout.py, 3 frames).
COCO = {
    "images": [{"id": 11, "file_name": f"{STAMPS[1]}.png"}, {"id": 12, "file_name": f"row01/{STAMPS[2]}.png"}],
    "categories": [
        {"id": 1, "name": "beta_vulgaris", "supercategory": "crop"},
        {"id": 2, "name": "chenopodium", "supercategory": "weed"},
    ],
    "annotations": [
        {"id": 1, "image_id": 11, "category_id": 1, "segmentation": [[10, 10, 30, 10, 30, 30, 10, 30]]},
        {"id": 2, "image_id": 12, "category_id": 2, "segmentation": [[40, 5, 60, 5, 50, 25]]},
    ],
}
SETS = {"image_sets": {"train": [11], "valid": [], "eval": [12]}}
PARAMS = {"intrinsics": K, "extrinsics": E}
CSV = "ts, tx, ty, tz, qx, qy, qz, qw\n" + "".join(
    f"{s}, {0.026 * k:.6f}, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0\n" for k, s in enumerate(["1587473226.9", *STAMPS])
)
JSON_LEAVES = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64)
    | st.sampled_from([math.nan, math.inf, 1e300, -1.5, 0.5])
    | st.text(max_size=8)
)
JSON_VALUES = st.recursive(
    JSON_LEAVES,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)


@st.composite
def mutated_tree(draw: st.DrawFn, tree: Any) -> Any:
    """``tree`` (JSON-like) with one to three nodes replaced by random values, or removed."""
    tree = json.loads(json.dumps(tree))
    for _ in range(draw(st.integers(1, 3))):
        node: Any = tree
        parent: Any = None
        key: Any = None
        while isinstance(node, dict | list) and node and draw(st.integers(0, 2)):
            keys = list(node) if isinstance(node, dict) else list(range(len(node)))
            parent, key = node, draw(st.sampled_from(keys))
            node = node[key]
        if parent is None:
            tree = draw(JSON_VALUES) if draw(st.integers(0, 9)) == 0 else tree
        elif draw(st.booleans()):
            parent[key] = draw(JSON_VALUES)
        elif isinstance(parent, dict):
            del parent[key]
        else:
            parent.pop(key)
    return tree


def text_inputs(tree: Any, dump: Callable[[Any], str]) -> st.SearchStrategy[bytes]:
    """A file's bytes: the valid content with nodes changed (re-serialised), or its bytes mutated."""
    valid = dump(tree).encode()
    return mutated_tree(tree).map(lambda t: dump(t).encode()) | mutated(st.just(valid))


def _dump_json(tree: Any) -> str:
    return json.dumps(tree)  # NaN and Infinity as Python's json writes and reads them


def _dump_yaml(tree: Any) -> str:
    return yaml.safe_dump(tree)


@functools.cache
def _scratch() -> Path:
    """A folder in the layout's shape, rewritten file by file per example (hypothesis cannot take tmp_path)."""
    root = Path(tempfile.mkdtemp(prefix="croptrail-fuzz-")) / "SB20"
    (root / "row01" / "depth").mkdir(parents=True)
    return root


def _coco_target(value: tuple[bytes, bytes]) -> None:
    coco, sets = value
    root = _scratch()
    (root / "SB20.json").write_bytes(coco)
    (root / "SB20.yaml").write_bytes(sets)
    read_coco(root, None)


def _params_target(value: bytes) -> None:
    folder = _scratch() / "row01"
    (folder / "params.yaml").write_bytes(value)
    read_recording_params(folder)


def _csv_target(value: bytes) -> None:
    path = _scratch() / "row01" / "odometry.csv"
    path.write_bytes(value)
    read_csv_poses(path)


@functools.cache
def _image_file_bases() -> tuple[bytes, ...]:
    p = _pictures()
    return (_png(p["rgb"]), _png(p["depth"]), _jpeg(p["rgb"]), _png(p["grey"]))


def _image_file_target(value: tuple[bool, bytes]) -> None:
    as_depth, data = value
    path = _scratch() / "row01" / "depth" / "1587473227.000000.png"
    path.write_bytes(data)
    if as_depth:
        _read_depth(path, (6, 8), ExtractConfig())
    else:
        _read_rgb(path, (6, 8))


FAMILIES: tuple[Family, ...] = (
    Family("image (raw, every encoding)", raw_images(), _decode_message),
    Family("compressed (jpeg, png)", compressed_images(), _decode_message),
    Family("compressedDepth png", compressed_depth("png"), _decode_message),
    Family("compressedDepth rvl", compressed_depth("rvl"), _decode_message),
    Family("rvl codec", mutated(st.sampled_from(_rvl_bases())), decode_rvl),
    Family("camera_info", camera_infos(), lambda msg: parse_camera_info(msg, "fuzz.bag /camera_info")),
    Family("tf / tf_static", tf_messages(), _handle_tf),
    Family("serialised messages (CDR)", serialised_messages(), _read_serialised),
    Family(
        "layout COCO json + image sets",
        st.tuples(text_inputs(COCO, _dump_json), st.just(_dump_yaml(SETS).encode()))
        | st.tuples(st.just(_dump_json(COCO).encode()), text_inputs(SETS, _dump_yaml)),
        _coco_target,
    ),
    Family("layout params.yaml", text_inputs(PARAMS, _dump_yaml), _params_target),
    Family("layout odometry csv", mutated(st.just(CSV.encode())), _csv_target),
    Family(
        "layout image files",
        st.tuples(st.booleans(), mutated(st.sampled_from(_image_file_bases()))),
        _image_file_target,
    ),
)


# -------------------------------------------------------------------------------------------------- tests


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES, ids=lambda f: f.name)
def test_fuzzed_inputs_decode_or_give_a_croptrail_error(family: Family) -> None:
    seen: dict[str, int] = {"ok": 0, "refused": 0}

    @FUZZ
    @given(value=family.inputs)
    def check(value: Any) -> None:
        seen[outcome(family, value)] += 1

    check()
    assert seen["refused"] > 0, f"{family.name}: no input was refused, so the inputs are not hostile: {seen}"


def test_a_huge_stated_size_is_refused_before_allocating() -> None:
    """A PNG header, an RVL block and a raw Image stating 10^10 pixels are refused from their sizes alone."""
    png = bytearray(_png(_pictures()["rgb"]))
    png[16:24] = struct.pack(">II", 100_000, 100_000)
    msg = TS.types[COMPRESSED](header=_header(), format="png", data=_payload(bytes(png)))
    with pytest.raises(CroptrailError, match="100000x100000 pixels"):
        decode_any(msg, COMPRESSED)
    rvl = bytearray(encode_rvl(_pictures()["depth"]))
    rvl[:8] = struct.pack("<II", 100_000, 100_000)
    with pytest.raises(CroptrailError, match="100000x100000"):
        decode_rvl(bytes(rvl))
    raw = TS.types[IMAGE](
        header=_header(),
        height=100_000,
        width=100_000,
        encoding="rgb8",
        is_bigendian=0,
        step=300_000,
        data=_payload(b"\0" * 64),
    )
    with pytest.raises(CroptrailError, match="truncated or corrupt"):
        decode_any(raw, IMAGE)


def test_a_published_layout_with_a_corrupt_file_is_refused_and_leaves_no_store(tmp_path: Path) -> None:
    """End to end: a recording folder whose odometry CSV has a NaN row is named by extract, nothing written."""
    root = tmp_path / "SB20"
    rec = root / "row01"
    (rec / "depth").mkdir(parents=True)
    p = _pictures()
    for stem in STAMPS:
        (rec / f"{stem}.png").write_bytes(_png(p["rgb"]))
        (rec / "depth" / f"{stem}.png").write_bytes(_png(p["depth"]))
    (rec / "params.yaml").write_text(_dump_yaml(PARAMS))
    (rec / "odometry.csv").write_text(CSV.replace("0.026000, 0.0", "nan, 0.0", 1))
    (root / "SB20.json").write_text(_dump_json(COCO))
    (root / "SB20.yaml").write_text(_dump_yaml(SETS))
    out = tmp_path / "raw.zarr"
    with pytest.raises(CroptrailError, match=r"odometry.csv:3: the pose .* is not finite"):
        extract(ExtractConfig(inputs=[str(root)], out=str(out)))
    assert not out.exists() and not list(tmp_path.glob(".raw.zarr*"))
    (rec / "odometry.csv").write_text(CSV)
    [summary] = extract(ExtractConfig(inputs=[str(root)], out=str(out)))
    assert summary.frames == 3 and summary.labelled == 2


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["ros1", "mcap", "sqlite3"])
def test_damaged_bags_are_refused_as_damaged_or_extracted(
    fmt: str, simulated_bag: Callable[..., Path], tmp_path: Path
) -> None:
    """Bytes flipped, zeroed or cut in a real bag (a file, or one file of a ROS 2 folder): extract either reads
    it or says the bag is damaged (an ExtractError), never a traceback from the reader's internals."""
    import random
    import shutil

    bag = simulated_bag(fmt)
    rng = random.Random(16)
    outcomes = []
    for trial in range(4):
        work = tmp_path / f"bag{trial}"
        if bag.is_file():
            work.mkdir()
            target = work / bag.name
            shutil.copy(bag, target)
            victim = target
        else:
            target = shutil.copytree(bag, work / bag.name)
            victim = max((p for p in target.iterdir() if p.suffix in (".mcap", ".db3")), key=lambda p: p.stat().st_size)
        data = bytearray(victim.read_bytes())
        at = rng.randrange(len(data) // 8, len(data))
        kind = ("flip", "zero", "cut", "flip")[trial]
        if kind == "flip":
            for k in rng.sample(range(at, len(data)), 40):
                data[k] ^= 0xFF
        elif kind == "zero":
            data[at : at + 4096] = bytes(len(data[at : at + 4096]))
        else:
            del data[at:]
        victim.write_bytes(bytes(data))
        out = tmp_path / f"raw{trial}.zarr"
        try:
            extract(ExtractConfig(inputs=[str(target)], out=str(out)))
            outcomes.append("read")
        except CroptrailError as exc:
            assert str(target) in str(exc), exc
            assert not out.exists() and not list(tmp_path.glob(f".raw{trial}.zarr*"))
            outcomes.append("refused")
    assert "refused" in outcomes, outcomes


def test_a_corrupt_image_in_a_bag_is_named_by_topic_and_message_index(
    simulated_bag: Callable[..., Path], tmp_path: Path
) -> None:
    from conftest import no_store_left, rewrite_bag

    topic = "/camera/color/image_raw"

    def corrupt(msg: Any, k: int, receive_ns: int) -> Any:
        if k == 3:
            msg.data = msg.data[: len(msg.data) // 2]
        return msg

    bag = rewrite_bag(simulated_bag("ros1"), tmp_path / "bags" / "cut_image.bag", edit={topic: corrupt})
    out = tmp_path / "raw.zarr"
    with pytest.raises(
        CroptrailError, match=rf"cut_image.bag: color message 3 on {topic}: Image .* truncated or corrupt"
    ):
        extract(ExtractConfig(inputs=[str(bag)], out=str(out)))
    no_store_left(out)
