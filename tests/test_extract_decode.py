"""Tests of ``stages.extract.decode``: every decoder fed messages built the way rosbags builds them.

Raw images are checked by hypothesis round trips over every encoding, random sizes, random row
padding (filled with garbage, so that a decoder ignoring ``step`` fails) and both byte orders.
RVL is checked three ways: against a hand-derived golden payload, bit for bit against a scalar
transcription of the algorithm (so that an error shared by the vectorised encoder and decoder
cannot hide behind their round trip), and by round trips on random sparse depth images.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from data_schema.errors import CroptrailError
from stages.extract.decode import (
    COMPRESSED_DEPTH_PNG_FORMAT,
    COMPRESSED_DEPTH_RVL_FORMAT,
    decode_any,
    decode_compressed,
    decode_compressed_depth,
    decode_image,
    depth_to_mm,
    encode_compressed_depth_png,
    encode_compressed_depth_rvl,
)
from stages.extract.errors import DecodeError, ExtractError
from stages.extract.rvl import decode_rvl, encode_rvl

TS = get_typestore(Stores.ROS2_HUMBLE)
TS1 = get_typestore(Stores.ROS1_NOETIC)
IMAGE, COMPRESSED = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"
TUM_DEPTH = Path("/work/shared/data/real/tum_single_frame/TUM_depth.png")

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# encoding -> (channels, little-endian dtype of one channel)
RAW = {
    "rgb8": (3, "<u1"),
    "bgr8": (3, "<u1"),
    "rgba8": (4, "<u1"),
    "bgra8": (4, "<u1"),
    "mono8": (1, "<u1"),
    "mono16": (1, "<u2"),
    "16UC1": (1, "<u2"),
    "32FC1": (1, "<f4"),
}


# ---------------------------------------------------------------------------------------------- helpers


def header(ts: Any = TS) -> Any:
    stamp = ts.types["builtin_interfaces/msg/Time"](sec=12, nanosec=500_000_000)
    fields = {"stamp": stamp, "frame_id": "camera_color_optical_frame"}
    if "seq" in ts.types["std_msgs/msg/Header"].__dataclass_fields__:  # ROS 1
        fields["seq"] = 0
    return ts.types["std_msgs/msg/Header"](**fields)


def raw_msg(wire: np.ndarray, encoding: str, *, big_endian: bool = False, pad: int = 0, ts: Any = TS) -> Any:
    """A sensor_msgs/Image whose rows hold ``wire`` (in wire channel order) plus ``pad`` garbage bytes."""
    height, width = wire.shape[:2]
    ordered = wire.astype(wire.dtype.newbyteorder(">" if big_endian else "<"))
    rows = np.ascontiguousarray(ordered).view(np.uint8).reshape(height, -1)
    rows = np.hstack([rows, np.full((height, pad), 0xA5, np.uint8)])
    return ts.types[IMAGE](
        header=header(ts),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=int(big_endian),
        step=rows.shape[1],
        data=rows.reshape(-1).copy(),
    )


def compressed_msg(data: bytes | np.ndarray, fmt: str) -> Any:
    return TS.types[COMPRESSED](header=header(), format=fmt, data=np.frombuffer(bytes(data), np.uint8).copy())


def cdr_round_trip(msg: Any, msgtype: str) -> Any:
    """Serialise and deserialise, so that attribute types are exactly what rosbags hands the extractor."""
    return TS.deserialize_cdr(TS.serialize_cdr(msg, msgtype), msgtype)


def truth_and_wire(encoding: str, height: int, width: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(what decode_image must return, what the camera puts on the wire) for one encoding."""
    channels, dtype = RAW[encoding]
    if dtype == "<f4":
        truth = (rng.standard_normal((height, width)) * 10).astype(np.float32)
        truth[rng.random((height, width)) < 0.2] = rng.choice([np.nan, np.inf, -np.inf, 0.0])
        return truth, truth
    info = np.iinfo(np.dtype(dtype))
    pixels = rng.integers(0, info.max + 1, (height, width, channels) if channels > 1 else (height, width))
    pixels = pixels.astype(np.dtype(dtype).newbyteorder("="))
    if encoding == "rgb8":
        return pixels, pixels
    if encoding == "bgr8":
        return pixels[..., ::-1], pixels
    if encoding == "rgba8":
        return pixels[..., :3], pixels
    if encoding == "bgra8":
        return pixels[..., 2::-1], pixels
    return pixels, pixels


def png_bytes(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def sparse_depth(rng: np.random.Generator, height: int, width: int, zero_fraction: float, max_value: int) -> np.ndarray:
    depth = rng.integers(1, max_value + 1, (height, width)).astype(np.uint16)
    depth[rng.random((height, width)) < zero_fraction] = 0
    return depth


def reference_rvl(flat: list[int]) -> bytes:
    """RVL written one nibble at a time, straight from the format's description (the test oracle)."""
    words: list[int] = []
    word, count = 0, 0

    def put(value: int) -> None:
        nonlocal word, count
        while True:
            nibble, value = value & 7, value >> 3
            word = (word << 4) | nibble | (8 if value else 0)
            count += 1
            if count == 8:
                words.append(word)
                word, count = 0, 0
            if not value:
                return

    i, previous = 0, 0
    while i < len(flat):
        j = i
        while j < len(flat) and flat[j] == 0:
            j += 1
        put(j - i)
        k = j
        while k < len(flat) and flat[k] != 0:
            k += 1
        put(k - j)
        for value in flat[j:k]:
            delta = value - previous
            put(2 * delta if delta >= 0 else -2 * delta - 1)  # zig-zag
            previous = value
        i = k
    if count:
        words.append(word << (4 * (8 - count)))
    return np.array(words, dtype="<u4").tobytes()


def inverse_depth_payload(metres: np.ndarray, codec: str, depth_max: float = 10.0, z0: float = 100.0) -> bytes:
    """A 32FC1 compressedDepth payload quantised as image_transport_plugins' publisher does."""
    quant_a = np.float32(z0 * (z0 + 1.0))
    quant_b = np.float32(1.0 - quant_a / np.float32(depth_max))
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = quant_a / metres.astype(np.float32) + quant_b
    inverse = np.where(metres < depth_max, inverse, 0)  # NaN compares False: stored as 0, like upstream
    inverse = np.clip(np.nan_to_num(inverse, nan=0.0, posinf=0.0), 0, 65535).astype(np.uint16)
    head = np.array([(0, quant_a, quant_b)], dtype=[("f", "<i4"), ("a", "<f4"), ("b", "<f4")]).tobytes()
    return head + (png_bytes(inverse) if codec == "png" else encode_rvl(inverse))


# ---------------------------------------------------------------------------------------------- raw Image


@FAST
@given(
    encoding=st.sampled_from(sorted(RAW)),
    height=st.integers(1, 12),
    width=st.integers(1, 12),
    pad=st.integers(0, 9),
    big_endian=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_raw_round_trip_every_encoding(
    encoding: str, height: int, width: int, pad: int, big_endian: bool, seed: int
) -> None:
    truth, wire = truth_and_wire(encoding, height, width, np.random.default_rng(seed))
    out = decode_image(raw_msg(wire, encoding, big_endian=big_endian, pad=pad))
    assert out.dtype == truth.dtype.newbyteorder("=") and out.dtype.isnative
    assert out.shape == truth.shape and out.flags.c_contiguous
    np.testing.assert_array_equal(out, truth)


@pytest.mark.parametrize("encoding", sorted(RAW))
def test_raw_after_cdr_and_ros1_serialisation(encoding: str) -> None:
    truth, wire = truth_and_wire(encoding, 5, 7, np.random.default_rng(1))
    msg2 = cdr_round_trip(raw_msg(wire, encoding, pad=3), IMAGE)
    assert isinstance(msg2.data, np.ndarray) and msg2.data.dtype == np.uint8
    np.testing.assert_array_equal(decode_image(msg2), truth)
    ros1 = raw_msg(wire, encoding, big_endian=True, pad=1, ts=TS1)
    msg1 = TS1.deserialize_ros1(TS1.serialize_ros1(ros1, IMAGE), IMAGE)
    np.testing.assert_array_equal(decode_image(msg1), truth)


def test_raw_output_shapes_and_dtypes() -> None:
    rng = np.random.default_rng(2)
    expected = {
        "rgb8": ((4, 6, 3), np.uint8),
        "bgra8": ((4, 6, 3), np.uint8),
        "mono8": ((4, 6), np.uint8),
        "16UC1": ((4, 6), np.uint16),
        "mono16": ((4, 6), np.uint16),
        "32FC1": ((4, 6), np.float32),
    }
    for encoding, (shape, dtype) in expected.items():
        out = decode_image(raw_msg(truth_and_wire(encoding, 4, 6, rng)[1], encoding))
        assert (out.shape, out.dtype) == (shape, np.dtype(dtype)), encoding


def test_raw_big_endian_flag_is_honoured() -> None:
    wire = np.array([[1, 256, 0x1234]], dtype=np.uint16)
    msg = raw_msg(wire, "16UC1", big_endian=True)
    np.testing.assert_array_equal(decode_image(msg), wire)
    msg.is_bigendian = 0  # the same bytes read little-endian must give byte-swapped values
    np.testing.assert_array_equal(decode_image(msg), wire.byteswap())


def test_raw_is_a_view_when_nothing_changes() -> None:
    truth, wire = truth_and_wire("rgb8", 8, 8, np.random.default_rng(3))
    msg = raw_msg(wire, "rgb8")
    assert np.shares_memory(decode_image(msg), msg.data)
    depth = raw_msg(truth_and_wire("16UC1", 8, 8, np.random.default_rng(3))[1], "16UC1")
    assert np.shares_memory(decode_image(depth), depth.data)


def test_raw_unsupported_encoding_names_it_and_the_supported_ones() -> None:
    msg = raw_msg(np.zeros((2, 4), np.uint16), "yuv422")
    with pytest.raises(DecodeError, match="yuv422") as info:
        decode_image(msg)
    assert "rgb8" in str(info.value) and "32FC1" in str(info.value)
    assert "12.5" in str(info.value)  # the message's stamp, so the user can find it
    assert isinstance(info.value, ExtractError) and isinstance(info.value, CroptrailError)


def test_raw_truncated_data_and_short_step_are_refused() -> None:
    msg = raw_msg(np.zeros((3, 4, 3), np.uint8), "rgb8", pad=2)
    msg.data = msg.data[:-1]
    with pytest.raises(DecodeError, match=r"41 bytes.*height\*step = 42"):
        decode_image(msg)
    msg = raw_msg(np.zeros((3, 4), np.uint16), "16UC1")
    msg.step = 7
    msg.data = np.zeros(21, np.uint8)
    with pytest.raises(DecodeError, match="step 7 bytes, less than the 8"):
        decode_image(msg)


# ---------------------------------------------------------------------------------------------- JPEG / PNG


@FAST
@given(
    height=st.integers(1, 24),
    width=st.integers(1, 24),
    fmt=st.sampled_from(["png", "rgb8; png compressed bgr8", "bgr8; png compressed", "bgr8; png compressed bgr8"]),
    seed=st.integers(0, 2**32 - 1),
)
def test_png_colour_round_trip_is_exact_and_rgb(height: int, width: int, fmt: str, seed: int) -> None:
    rgb = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    out = decode_compressed(compressed_msg(png_bytes(rgb[..., ::-1]), fmt))  # OpenCV writes BGR input
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, rgb)


def test_png_grey_16bit_alpha_and_rgb_payload() -> None:
    rng = np.random.default_rng(4)
    grey = rng.integers(0, 256, (9, 11), dtype=np.uint8)
    np.testing.assert_array_equal(decode_compressed(compressed_msg(png_bytes(grey), "mono8; png compressed")), grey)
    grey16 = rng.integers(0, 65536, (9, 11), dtype=np.uint16)
    out16 = decode_compressed(compressed_msg(png_bytes(grey16), "mono16; png compressed"))
    assert out16.dtype == np.uint16
    np.testing.assert_array_equal(out16, grey16)
    rgba = rng.integers(0, 256, (9, 11, 4), dtype=np.uint8)
    bgra = rgba[..., [2, 1, 0, 3]]
    np.testing.assert_array_equal(
        decode_compressed(compressed_msg(png_bytes(bgra), "bgra8; png compressed")), rgba[..., :3]
    )
    rgb16 = rng.integers(0, 65536, (9, 11, 3), dtype=np.uint16)
    np.testing.assert_array_equal(decode_compressed(compressed_msg(png_bytes(rgb16[..., ::-1]), "png")), rgb16)
    # compressed_image_transport's "compressed rgb8": the file's channels are RGB already, not swapped
    rgb = rng.integers(0, 256, (9, 11, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_compressed(compressed_msg(png_bytes(rgb), "rgb8; png compressed rgb8")), rgb)


@pytest.mark.parametrize("fmt", ["jpeg", "rgb8; jpeg compressed bgr8", "bgr8; jpeg compressed bgr8"])
def test_jpeg_round_trip_within_tolerance_and_rgb(fmt: str) -> None:
    rgb = np.zeros((64, 96, 3), np.uint8)
    rgb[:32, :48] = (220, 20, 20)  # red, green, blue and a gradient: a channel swap cannot pass
    rgb[:32, 48:] = (20, 220, 20)
    rgb[32:, :48] = (20, 20, 220)
    rgb[32:, 48:] = np.linspace(0, 255, 48, dtype=np.uint8)[None, :, None]
    ok, jpg = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    out = decode_compressed(cdr_round_trip(compressed_msg(jpg.tobytes(), fmt), COMPRESSED))
    assert out.shape == rgb.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - rgb).mean() < 3
    assert out[8:24, 8:40, 0].mean() > 200 and out[8:24, 8:40, 2].mean() < 50  # red stays red


def test_compressed_garbage_empty_and_truncated_are_refused() -> None:
    with pytest.raises(DecodeError, match=r"'jpeg', 80 bytes.*not a decodable JPEG or PNG"):
        decode_compressed(compressed_msg(b"not an image" * 6 + b"12345678", "jpeg"))
    with pytest.raises(DecodeError, match="0 bytes"):
        decode_compressed(compressed_msg(b"", "png"))
    ok, jpg = cv2.imencode(".jpg", np.random.default_rng(5).integers(0, 256, (48, 64, 3), dtype=np.uint8))
    with pytest.raises(DecodeError):
        decode_compressed(compressed_msg(jpg.tobytes()[: jpg.size // 2], "jpeg"))
    with pytest.raises(DecodeError, match="decode_compressed_depth"):
        decode_compressed(
            compressed_msg(encode_compressed_depth_png(np.ones((2, 2), np.uint16)), COMPRESSED_DEPTH_PNG_FORMAT)
        )


# ---------------------------------------------------------------------------------------------- RVL


def test_rvl_golden_payload() -> None:
    # [[0, 0, 5]]: cols 3, rows 1; values 2 (zeros), 1 (non-zeros), zig-zag(5) = 10 = 0b001_010
    # -> nibbles 2, 1, 0xA (010 + "more"), 1, padding 0000 -> word 0x21A10000, stored little-endian.
    expected = bytes.fromhex("03000000010000000000a121")
    depth = np.array([[0, 0, 5]], np.uint16)
    assert encode_rvl(depth) == expected
    np.testing.assert_array_equal(decode_rvl(expected), depth)


@FAST
@given(
    height=st.integers(1, 30),
    width=st.integers(1, 30),
    zero_fraction=st.floats(0.0, 1.0),
    max_value=st.sampled_from([1, 7, 300, 5000, 65535]),
    seed=st.integers(0, 2**32 - 1),
)
def test_rvl_matches_reference_and_round_trips(
    height: int, width: int, zero_fraction: float, max_value: int, seed: int
) -> None:
    depth = sparse_depth(np.random.default_rng(seed), height, width, zero_fraction, max_value)
    block = encode_rvl(depth)
    assert block[8:] == reference_rvl(depth.reshape(-1).tolist())
    assert np.frombuffer(block[:8], "<u4").tolist() == [width, height]
    out = decode_rvl(block)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, depth)


@FAST
@given(
    height=st.integers(1, 40),
    width=st.integers(1, 40),
    zero_fraction=st.floats(0.0, 1.0),
    max_value=st.sampled_from([1, 300, 5000, 65535]),
    codec=st.sampled_from(["png", "rvl"]),
    seed=st.integers(0, 2**32 - 1),
)
def test_compressed_depth_round_trip_is_exact(
    height: int, width: int, zero_fraction: float, max_value: int, codec: str, seed: int
) -> None:
    depth = sparse_depth(np.random.default_rng(seed), height, width, zero_fraction, max_value)
    if codec == "png":
        msg = compressed_msg(encode_compressed_depth_png(depth), COMPRESSED_DEPTH_PNG_FORMAT)
    else:
        msg = compressed_msg(encode_compressed_depth_rvl(depth), COMPRESSED_DEPTH_RVL_FORMAT)
    out = decode_any(msg, COMPRESSED)
    assert out.dtype == np.uint16 and out.shape == depth.shape
    np.testing.assert_array_equal(out, depth)


def test_compressed_depth_after_cdr_and_old_format_strings() -> None:
    depth = sparse_depth(np.random.default_rng(6), 16, 20, 0.3, 9000)
    payload = encode_compressed_depth_png(depth)
    for fmt in ("16UC1; compressedDepth png", "16UC1; compressedDepth", "compressedDepth", "mono16; compressedDepth"):
        out = decode_compressed_depth(cdr_round_trip(compressed_msg(payload, fmt), COMPRESSED))
        np.testing.assert_array_equal(out, depth, err_msg=fmt)
    scaled = decode_compressed_depth(compressed_msg(payload, COMPRESSED_DEPTH_PNG_FORMAT), depth_scale=5000)
    np.testing.assert_array_equal(scaled, np.rint(depth / 5.0).astype(np.uint16))


@pytest.mark.parametrize("codec", ["png", "rvl"])
def test_compressed_depth_32fc1_dequantises_to_mm(codec: str) -> None:
    rng = np.random.default_rng(7)
    metres = rng.uniform(0.3, 9.5, (24, 32)).astype(np.float32)
    metres[0, :4] = (np.nan, np.inf, 12.0, 0.0)  # invalid, infinite, beyond depth_max, zero
    fmt = f"32FC1; compressedDepth {codec}"
    out = decode_compressed_depth(compressed_msg(inverse_depth_payload(metres, codec), fmt))
    assert out.dtype == np.uint16
    assert out[0, :4].tolist() == [0, 0, 0, 0]
    truth = metres[1:].astype(np.float64) * 1000
    step_mm = 1000 * (truth / 1000) ** 2 / (100 * 101)  # one quantisation step of inverse depth (8.9 mm at 9.5 m)
    assert np.all(np.abs(out[1:] - truth) <= step_mm + 1)  # plus rounding to whole mm
    assert np.abs(out[1:] - truth).mean() < 3


def test_compressed_depth_32fc1_inferred_from_header_when_format_lacks_encoding() -> None:
    metres = np.full((4, 5), 2.0, np.float32)
    out = decode_compressed_depth(compressed_msg(inverse_depth_payload(metres, "png"), "compressedDepth"))
    assert np.all(np.abs(out.astype(int) - 2000) <= 1)


def _broken_depth_payload(case: str) -> tuple[bytes, str]:
    rng = np.random.default_rng(8)
    rvl = encode_compressed_depth_rvl(sparse_depth(rng, 12, 16, 0.2, 4000))
    dense = encode_compressed_depth_rvl(sparse_depth(rng, 12, 16, 0.0, 4000))  # one run: any other size is wrong
    return {
        "header only": (rvl[:12], COMPRESSED_DEPTH_RVL_FORMAT),
        "garbage png": (rvl[:12] + b"garbage!" * 8, COMPRESSED_DEPTH_PNG_FORMAT),
        "rvl read as png": (rvl, COMPRESSED_DEPTH_PNG_FORMAT),
        "truncated rvl": (rvl[: 12 + 8 + (len(rvl) - 20) // 2], COMPRESSED_DEPTH_RVL_FORMAT),
        "no rvl size": (rvl[:16], COMPRESSED_DEPTH_RVL_FORMAT),
        "zero size": (rvl[:12] + bytes(8) + rvl[20:], COMPRESSED_DEPTH_RVL_FORMAT),
        "runs overshoot": (dense[:12] + np.array([16, 6], "<u4").tobytes() + dense[20:], COMPRESSED_DEPTH_RVL_FORMAT),
        "unknown codec": (rvl, "16UC1; compressedDepth zstd"),
        "8-bit png": (rvl[:12] + png_bytes(np.ones((4, 4), np.uint8)), COMPRESSED_DEPTH_PNG_FORMAT),
    }[case]


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("header only", "not more than the 12-byte"),
        ("garbage png", "not a decodable"),
        ("rvl read as png", "not a decodable"),
        ("truncated rvl", "truncated"),
        ("no rvl size", "8-byte size prefix"),
        ("zero size", "0x0"),
        ("runs overshoot", "runs cover 192 pixels of a 16x6 image"),
        ("unknown codec", "not a compressedDepth format"),
        ("8-bit png", "uint8 PNG.*single-channel 16-bit"),
    ],
)
def test_compressed_depth_errors(case: str, message: str) -> None:
    payload, fmt = _broken_depth_payload(case)
    with pytest.raises(DecodeError, match=message):
        decode_compressed_depth(compressed_msg(payload, fmt))


def test_rvl_encoder_refuses_non_depth_input() -> None:
    for bad in (np.zeros((2, 3), np.float32), np.zeros((2, 3, 1), np.uint16), np.zeros((0, 3), np.uint16)):
        with pytest.raises(ValueError, match="uint16"):
            encode_rvl(bad)


# ---------------------------------------------------------------------------------------------- depth_to_mm


def test_depth_to_mm_16bit() -> None:
    raw = np.array([[0, 5000, 2500, 12075, 65535]], np.uint16)
    assert depth_to_mm(raw, "16UC1") is raw  # millimetres already: no copy
    np.testing.assert_array_equal(depth_to_mm(raw, "16UC1", depth_scale=5000), [[0, 1000, 500, 2415, 13107]])
    np.testing.assert_array_equal(depth_to_mm(raw, "mono16", depth_scale=500), [[0, 10000, 5000, 24150, 0]])
    assert depth_to_mm(raw, "16UC1", depth_scale=5000).dtype == np.uint16


def test_depth_to_mm_float_invalid_values_become_zero() -> None:
    metres = np.array([np.nan, np.inf, -np.inf, -0.5, 0.0, 0.0004, 0.0006, 1.2346, 65.535, 65.536, 1e9], np.float32)
    out = depth_to_mm(metres, "32FC1")
    assert out.dtype == np.uint16
    assert out.tolist() == [0, 0, 0, 0, 0, 0, 1, 1235, 65535, 0, 0]


@FAST
@given(seed=st.integers(0, 2**32 - 1), size=st.integers(1, 500))
def test_depth_to_mm_recovers_mm_stored_as_float_metres(seed: int, size: int) -> None:
    mm = np.random.default_rng(seed).integers(0, 65536, size).astype(np.uint16)
    np.testing.assert_array_equal(depth_to_mm((mm / 1000.0).astype(np.float32), "32FC1"), mm)


def test_depth_to_mm_refuses_bad_arguments() -> None:
    for scale in (0, -5000, float("nan")):
        with pytest.raises(ExtractError, match="depth_scale"):
            depth_to_mm(np.ones(3, np.uint16), "16UC1", depth_scale=scale)
    with pytest.raises(DecodeError, match="float32"):
        depth_to_mm(np.ones(3, np.float32), "16UC1")
    with pytest.raises(DecodeError, match="uint16"):
        depth_to_mm(np.ones(3, np.uint16), "32FC1")
    with pytest.raises(DecodeError, match="8UC3"):
        depth_to_mm(np.ones(3, np.uint16), "8UC3")


# ---------------------------------------------------------------------------------------------- dispatch


def test_decode_any_dispatches_on_type_and_format() -> None:
    rng = np.random.default_rng(9)
    rgb = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_any(raw_msg(rgb[..., ::-1], "bgr8"), IMAGE), rgb)
    np.testing.assert_array_equal(decode_any(compressed_msg(png_bytes(rgb[..., ::-1]), "png"), COMPRESSED), rgb)
    depth = sparse_depth(rng, 6, 8, 0.5, 3000)
    rvl = compressed_msg(encode_compressed_depth_rvl(depth), COMPRESSED_DEPTH_RVL_FORMAT)
    np.testing.assert_array_equal(decode_any(rvl, COMPRESSED), depth)
    with pytest.raises(DecodeError, match="sensor_msgs/msg/PointCloud2"):
        decode_any(rvl, "sensor_msgs/msg/PointCloud2")


# ---------------------------------------------------------------------------------------------- real frame


@pytest.mark.real
@pytest.mark.skipif(not TUM_DEPTH.exists(), reason=f"real TUM depth frame not present at {TUM_DEPTH}")
def test_real_tum_depth_frame() -> None:
    raw = cv2.imread(str(TUM_DEPTH), cv2.IMREAD_UNCHANGED)
    assert raw is not None and raw.dtype == np.uint16 and raw.ndim == 2
    mm = depth_to_mm(raw, "16UC1", depth_scale=5000)
    assert np.array_equal(mm == 0, raw == 0)  # holes stay holes, nothing valid became a hole
    assert 500 < np.median(mm[mm > 0]) < 5000
    block = encode_rvl(mm)
    assert len(block) < mm.nbytes  # RVL compresses a real frame
    np.testing.assert_array_equal(decode_rvl(block), mm)
    msg = cdr_round_trip(compressed_msg(encode_compressed_depth_rvl(mm), COMPRESSED_DEPTH_RVL_FORMAT), COMPRESSED)
    np.testing.assert_array_equal(decode_any(msg, COMPRESSED), mm)
