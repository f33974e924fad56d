"""Turn ROS image messages, as rosbags deserialises them, into numpy arrays.

This is the only place in croptrail that knows how cameras put pixels into bags. Everything downstream
sees three kinds of array: colour ``uint8 [H, W, 3]`` in RGB order, grey ``uint8 [H, W]`` (or
``uint16`` for 16-bit grey), and depth ``uint16 [H, W]`` in millimetres with 0 meaning "no measurement".

Three payload families are handled:

* ``sensor_msgs/Image`` (raw): the rows may be padded (``step``) and 16/32-bit pixels may be big-endian.
  Decoding is a reshape and a view of the message's byte array; a copy is made only where the layout
  must change (padding dropped, channels reordered, byte order swapped).
* ``sensor_msgs/CompressedImage`` from ``compressed_image_transport`` (JPEG or PNG), decoded by OpenCV.
* ``sensor_msgs/CompressedImage`` from ``compressed_depth_image_transport`` ("compressedDepth"): a
  12-byte header followed by a PNG or an RVL stream. rosbags and rosbags-image do not decode it, so
  this module does; the RVL stream inside (Wilson, "Fast Lossless Depth Image Compression", ISS 2017) is
  decoded, and encoded for the test suite and the simulator, by :mod:`stages.extract.rvl`.

Layout of a compressedDepth payload, as written by image_transport_plugins (ROS 1 and ROS 2 alike)::

    int32   compressionFormat   (0 = INV_DEPTH; written for both 16- and 32-bit images, never checked)
    float32 depthParam[2]       (depthQuantA, depthQuantB; zero for 16-bit images)
    ...     PNG file            ("...; compressedDepth png", or "...; compressedDepth" from old publishers)
    or
    uint32  cols, uint32 rows, then RVL words ("...; compressedDepth rvl")

For 32-bit (``32FC1``) images the PNG/RVL holds quantised inverse depth:
``value = depthQuantA / depth_m + depthQuantB`` truncated to uint16, 0 for invalid or too far, hence
``depth_m = depthQuantA / (value - depthQuantB)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final, Literal

import cv2
import numpy as np

from stages.extract.errors import DecodeError, ExtractError
from stages.extract.rvl import MAX_PIXELS, as_uint8, check_depth_u16, decode_rvl, encode_rvl

__all__ = [
    "COMPRESSED_DEPTH_PNG_FORMAT",
    "COMPRESSED_DEPTH_RVL_FORMAT",
    "SUPPORTED_RAW_ENCODINGS",
    "decode_any",
    "decode_compressed",
    "decode_compressed_depth",
    "decode_image",
    "decode_rvl",
    "depth_to_mm",
    "encode_compressed_depth_png",
    "encode_compressed_depth_rvl",
    "encode_rvl",
    "imdecode_checked",
    "sniff_image_size",
]

COMPRESSED_DEPTH_PNG_FORMAT: Final = "16UC1; compressedDepth png"
"""The ``format`` string to put beside :func:`encode_compressed_depth_png`'s payload."""
COMPRESSED_DEPTH_RVL_FORMAT: Final = "16UC1; compressedDepth rvl"
"""The ``format`` string to put beside :func:`encode_compressed_depth_rvl`'s payload."""

IMAGE_TYPES: Final = frozenset({"sensor_msgs/msg/Image", "sensor_msgs/Image"})
COMPRESSED_TYPES: Final = frozenset({"sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage"})

MM_PER_M: Final = 1000.0
MAX_MM: Final = np.iinfo(np.uint16).max
"""The largest depth a uint16 millimetre image can hold (65.535 m)."""


# --------------------------------------------------------------------------------------------------
# Raw sensor_msgs/Image
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _RawLayout:
    """How one raw encoding lays a pixel out in memory, and how to pick R, G, B from it."""

    channels: int
    dtype: np.dtype
    rgb: slice | None  # the channel selection giving RGB order; None for single-channel images
    cv_code: int | None = None  # the OpenCV conversion doing the same, ~5x faster than numpy's strided copy

    @property
    def bytes_per_pixel(self) -> int:
        return self.channels * self.dtype.itemsize


_RAW_LAYOUTS: Final[dict[str, _RawLayout]] = {
    "rgb8": _RawLayout(3, np.dtype(np.uint8), slice(None)),
    "bgr8": _RawLayout(3, np.dtype(np.uint8), slice(None, None, -1), cv2.COLOR_BGR2RGB),
    "rgba8": _RawLayout(4, np.dtype(np.uint8), slice(0, 3), cv2.COLOR_RGBA2RGB),
    "bgra8": _RawLayout(4, np.dtype(np.uint8), slice(2, None, -1), cv2.COLOR_BGRA2RGB),
    "mono8": _RawLayout(1, np.dtype(np.uint8), None),
    "mono16": _RawLayout(1, np.dtype("<u2"), None),
    "16uc1": _RawLayout(1, np.dtype("<u2"), None),
    "32fc1": _RawLayout(1, np.dtype("<f4"), None),
}
SUPPORTED_RAW_ENCODINGS: Final = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "16UC1", "32FC1")


def decode_image(msg: Any) -> np.ndarray:
    """Decode a raw ``sensor_msgs/Image`` into ``[H, W, 3]`` RGB or ``[H, W]``, in its natural dtype.

    Colour comes back in RGB order whatever the camera wrote (alpha dropped), ``mono8`` as uint8,
    ``16UC1``/``mono16`` as uint16 (raw units: call :func:`depth_to_mm` for depth), ``32FC1`` as float32.
    The result is C-contiguous and in native byte order. When nothing has to change (``rgb8``,
    ``mono8``, little-endian 16/32-bit, no row padding) it is a view of ``msg.data`` rather than a copy,
    and is then read-only if ``msg.data`` is: copy it before writing into it.
    """
    encoding = str(msg.encoding)
    layout = _raw_layout(encoding, msg)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = as_uint8(msg.data)
    row_bytes = width * layout.bytes_per_pixel
    _check_raw_size(encoding, height, width, step, row_bytes, data.size, msg)
    rows = data.reshape(height, step)[:, :row_bytes]  # a view: drops row padding without copying
    dtype = layout.dtype.newbyteorder(">" if bool(msg.is_bigendian) else "<")
    pixels = rows.view(dtype).reshape((height, width) if layout.channels == 1 else (height, width, layout.channels))
    if layout.cv_code is not None and pixels.size:  # OpenCV takes the padded rows as they are
        return cv2.cvtColor(pixels, layout.cv_code)
    if layout.rgb is not None:
        pixels = pixels[..., layout.rgb]
    # One copy at most, and only if the view is strided or not in native byte order.
    return np.ascontiguousarray(pixels, dtype=pixels.dtype.newbyteorder("="))


def _raw_layout(encoding: str, msg: Any) -> _RawLayout:
    layout = _RAW_LAYOUTS.get(encoding.strip().lower())
    if layout is None:
        raise DecodeError(
            f"Image{_where(msg)} has encoding {encoding!r}, which croptrail cannot decode; supported raw "
            f"encodings are {', '.join(SUPPORTED_RAW_ENCODINGS)}. Re-record the topic in one of those, "
            "or convert it (e.g. with image_proc) before extraction."
        )
    return layout


def _check_raw_size(encoding: str, height: int, width: int, step: int, row_bytes: int, size: int, msg: Any) -> None:
    """Refuse inconsistent sizes before reshaping, so that the user reads sizes, not a numpy error."""
    if height < 0 or width < 0:
        raise DecodeError(f"Image{_where(msg)} ({encoding}) has a negative size {width}x{height}.")
    if step < row_bytes:
        raise DecodeError(
            f"Image{_where(msg)} ({encoding}, {width}x{height}) has step {step} bytes, less than the "
            f"{row_bytes} bytes one row of {width} pixels needs: the message is corrupt or mislabelled."
        )
    if size != height * step:
        raise DecodeError(
            f"Image{_where(msg)} ({encoding}, {width}x{height}, step {step}) carries {size} bytes of data; "
            f"height*step = {height * step} were expected: the message is truncated or corrupt."
        )


# --------------------------------------------------------------------------------------------------
# sensor_msgs/CompressedImage from compressed_image_transport (JPEG, PNG)
# --------------------------------------------------------------------------------------------------


def decode_compressed(msg: Any) -> np.ndarray:
    """Decode a JPEG/PNG ``sensor_msgs/CompressedImage`` into ``[H, W, 3]`` RGB or ``[H, W]`` grey.

    OpenCV sniffs the codec from the bytes, so the ``format`` string ("jpeg", "png",
    "rgb8; jpeg compressed bgr8", "bgr8; png compressed", ...) is used only for one thing: as in
    compressed_image_transport's subscriber, a payload declared "compressed rgb..." holds its channels
    in RGB order already, every other colour payload in OpenCV's BGR order. Alpha is dropped; 16-bit
    PNGs stay uint16.
    """
    fmt = str(msg.format)
    if "compresseddepth" in fmt.lower():
        raise DecodeError(
            f"CompressedImage{_where(msg)} has format {fmt!r}: a compressedDepth payload, which "
            "decode_compressed does not read; use decode_compressed_depth (or decode_any)."
        )
    image = _imdecode(as_uint8(msg.data), fmt, msg)
    return _to_rgb(image, payload_is_bgr=not _declares_rgb_payload(fmt), fmt=fmt, msg=msg)


def _imdecode(data: np.ndarray, fmt: str, msg: Any) -> np.ndarray:
    return imdecode_checked(data, cv2.IMREAD_UNCHANGED, f"CompressedImage{_where(msg)}", f"format {fmt!r}")


_PNG_SIGNATURE: Final = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF: Final = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers (not DHT/JPG/DAC)
_JPEG_NO_LENGTH: Final = frozenset({0x01, *range(0xD0, 0xD8)})  # TEM, RSTn: markers without a length field


def sniff_image_size(data: np.ndarray | bytes) -> tuple[str, int, int] | None:
    """(codec, width, height) from a PNG's IHDR or a JPEG's start-of-frame, without decoding; None when the bytes
    are neither a PNG nor a JPEG, or end before their size is stated."""
    head = as_uint8(data)
    if head[:8].tobytes() == _PNG_SIGNATURE:
        if head.size < 24 or head[12:16].tobytes() != b"IHDR":
            return None
        width, height = (int.from_bytes(head[k : k + 4].tobytes(), "big") for k in (16, 20))
        return "png", width, height
    if head[:2].tobytes() != b"\xff\xd8":
        return None
    pos = 2
    while pos + 1 < head.size:
        if head[pos] != 0xFF:
            return None  # a JPEG's segments follow each other: anything else is corruption
        marker = int(head[pos + 1])
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in _JPEG_NO_LENGTH:
            pos += 2
            continue
        if pos + 4 > head.size or marker in (0xD9, 0xDA):  # EOI or the scan before any frame header
            return None
        if marker in _JPEG_SOF:
            if pos + 9 > head.size:
                return None
            height = int.from_bytes(head[pos + 5 : pos + 7].tobytes(), "big")
            width = int.from_bytes(head[pos + 7 : pos + 9].tobytes(), "big")
            return "jpeg", width, height
        pos += 2 + int.from_bytes(head[pos + 2 : pos + 4].tobytes(), "big")
    return None


def imdecode_checked(data: np.ndarray | bytes, flags: int, what: str, detail: str = "") -> np.ndarray:
    """``cv2.imdecode`` of a PNG or JPEG whose header states a size that fits :data:`MAX_PIXELS`, else DecodeError.

    The size is read from the header first, so that a corrupt one (10^10 pixels) is refused before OpenCV
    allocates for it. ``what`` names the payload in the error, ``detail`` (e.g. its format string) goes beside it.
    """
    data = as_uint8(data)
    found = sniff_image_size(data)
    start = data[:8].tobytes().hex() or "with nothing"
    detail = f"{detail}, " if detail else ""
    if found is None:
        raise DecodeError(
            f"{what} ({detail}{data.size} bytes, starting {start}) is not a decodable JPEG or PNG: the payload is "
            "corrupt, truncated or of a codec croptrail does not read (supported: jpeg, png, compressedDepth png/rvl)."
        )
    codec, width, height = found
    if width == 0 or height == 0 or width * height > MAX_PIXELS:
        raise DecodeError(
            f"{what} ({detail}{data.size} bytes): its {codec.upper()} header states {width}x{height} pixels (at "
            f"most {MAX_PIXELS} croptrail decodes): the payload is corrupt."
        )
    try:
        image = cv2.imdecode(data, flags)
    except cv2.error:  # OpenCV raises on some corrupt headers instead of returning None
        image = None
    if image is None:
        raise DecodeError(
            f"{what} ({detail}{data.size} bytes, a {width}x{height} {codec.upper()} by its header) cannot be "
            "decoded: the payload is corrupt or truncated."
        )
    return image


def _declares_rgb_payload(fmt: str) -> bool:
    """compressed_image_transport writes "<encoding>; <codec> compressed <payload encoding>"."""
    _, sep, tail = fmt.lower().partition(";")
    return bool(sep) and "compressed rgb" in tail


def _to_rgb(image: np.ndarray, *, payload_is_bgr: bool, fmt: str, msg: Any) -> np.ndarray:
    if image.ndim == 2:
        return image
    channels = image.shape[2]
    if channels == 1:
        return np.ascontiguousarray(image[..., 0])
    if channels == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if payload_is_bgr else image
    if channels == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB) if payload_is_bgr else np.ascontiguousarray(image[..., :3])
    raise DecodeError(
        f"CompressedImage{_where(msg)} (format {fmt!r}) decoded to {channels} channels; 1, 3 or 4 expected."
    )


# --------------------------------------------------------------------------------------------------
# sensor_msgs/CompressedImage from compressed_depth_image_transport ("compressedDepth")
# --------------------------------------------------------------------------------------------------

_HEADER_DTYPE: Final = np.dtype([("format", "<i4"), ("quant_a", "<f4"), ("quant_b", "<f4")])
_HEADER_BYTES: Final = _HEADER_DTYPE.itemsize  # 12
_INV_DEPTH: Final = 0  # compressionFormat enum value upstream writes for every payload
_DEPTH_BITS: Final[dict[str, int]] = {"16uc1": 16, "mono16": 16, "32fc1": 32}


@dataclass(frozen=True)
class _DepthFormat:
    bit_depth: int | None  # None when the format string does not name the encoding
    codec: Literal["png", "rvl"]


def decode_compressed_depth(msg: Any, depth_scale: float | None = None) -> np.ndarray:
    """Decode a compressedDepth ``sensor_msgs/CompressedImage`` into ``uint16 [H, W]`` millimetres.

    16-bit payloads are taken as millimetres (REP 118) unless ``depth_scale`` (units per metre) says
    otherwise; 32-bit payloads are dequantised from inverse depth to metres (NaN where the publisher
    stored 0, i.e. invalid or beyond its ``depth_max``) and then converted by :func:`depth_to_mm`.
    When the format string does not name the encoding, a non-zero ``depthQuantA`` in the header marks
    inverse depth, since upstream leaves the parameters zero for 16-bit images.
    """
    fmt_text = str(msg.format)
    fmt = _parse_depth_format(fmt_text, msg)
    data = as_uint8(msg.data)
    if data.size <= _HEADER_BYTES:
        raise DecodeError(
            f"CompressedImage{_where(msg)} (format {fmt_text!r}) has {data.size} bytes, not more than the "
            f"{_HEADER_BYTES}-byte compressedDepth header: the payload is empty or truncated."
        )
    header = np.frombuffer(data[:_HEADER_BYTES].tobytes(), dtype=_HEADER_DTYPE)[0]
    body = data[_HEADER_BYTES:]
    stored = _decode_png16(body, fmt_text, msg) if fmt.codec == "png" else decode_rvl(body)
    inverse = fmt.bit_depth == 32 or (fmt.bit_depth is None and float(header["quant_a"]) != 0.0)
    if inverse:
        metres = _inverse_depth_to_metres(stored, float(header["quant_a"]), float(header["quant_b"]))
        return depth_to_mm(metres, "32FC1", depth_scale)
    return depth_to_mm(stored, "16UC1", depth_scale)


def _parse_depth_format(fmt: str, msg: Any) -> _DepthFormat:
    """Read "<encoding>; compressedDepth [png|rvl]" the way image_transport_plugins' decoder does."""
    encoding, sep, tail = fmt.partition(";")
    tail = tail if sep else encoding  # very old publishers wrote just "compressedDepth"
    tail = tail.lower()
    if "compresseddepth rvl" in tail:
        codec: Literal["png", "rvl"] = "rvl"
    elif "compresseddepth png" in tail or ("compresseddepth" in tail and "compresseddepth " not in tail):
        codec = "png"
    else:
        raise DecodeError(
            f"CompressedImage{_where(msg)} has format {fmt!r}, which is not a compressedDepth format "
            "croptrail reads; supported: '<16UC1|32FC1>; compressedDepth png' and '...; compressedDepth rvl'."
        )
    return _DepthFormat(_DEPTH_BITS.get(encoding.strip().lower()) if sep else None, codec)


def _decode_png16(body: np.ndarray, fmt: str, msg: Any) -> np.ndarray:
    image = _imdecode(body, fmt, msg)
    if image.ndim != 2 or image.dtype != np.uint16:
        raise DecodeError(
            f"CompressedImage{_where(msg)} (format {fmt!r}) holds a {image.dtype} PNG of shape {image.shape}; "
            "compressedDepth PNGs are single-channel 16-bit."
        )
    return image


def _inverse_depth_to_metres(inverse: np.ndarray, quant_a: float, quant_b: float) -> np.ndarray:
    """Undo upstream's quantisation in float32, as its decoder does, so that values match bit for bit."""
    with np.errstate(divide="ignore", invalid="ignore"):
        metres = np.float32(quant_a) / (inverse.astype(np.float32) - np.float32(quant_b))
    metres[inverse == 0] = np.nan
    return metres


def encode_compressed_depth_png(depth: np.ndarray, png_level: int = 3) -> bytes:
    """Encode ``uint16 [H, W]`` depth as a 16UC1 compressedDepth PNG payload (header + PNG).

    Pair it with ``format = COMPRESSED_DEPTH_PNG_FORMAT``. ``png_level`` trades size for speed only:
    on a 640x480 TUM frame level 3 took 9 ms for 80 kB, upstream's default 9 took 215 ms for 64 kB.
    """
    depth = check_depth_u16(depth)
    ok, png = cv2.imencode(".png", depth, [cv2.IMWRITE_PNG_COMPRESSION, int(png_level)])
    if not ok:  # pragma: no cover - OpenCV only fails here on impossible inputs
        raise ValueError("OpenCV could not PNG-encode the depth image")
    return _depth_header() + png.tobytes()


def encode_compressed_depth_rvl(depth: np.ndarray) -> bytes:
    """Encode ``uint16 [H, W]`` depth as a 16UC1 compressedDepth RVL payload (header + cols, rows, RVL).

    Pair it with ``format = COMPRESSED_DEPTH_RVL_FORMAT``.
    """
    return _depth_header() + encode_rvl(depth)


def _depth_header() -> bytes:
    """The header upstream writes for 16-bit depth: INV_DEPTH and zero quantisation parameters."""
    return np.array([(_INV_DEPTH, 0.0, 0.0)], dtype=_HEADER_DTYPE).tobytes()


# --------------------------------------------------------------------------------------------------
# Depth units
# --------------------------------------------------------------------------------------------------

_INTEGER_DEPTH: Final = frozenset({"16uc1", "mono16", "uint16", "mm"})
_FLOAT_DEPTH: Final = frozenset({"32fc1", "float32", "m", "metres", "meters"})


def depth_to_mm(image: np.ndarray, encoding_or_kind: str, depth_scale: float | None = None) -> np.ndarray:
    """Convert a decoded depth image to ``uint16`` millimetres, 0 meaning "no measurement".

    ``encoding_or_kind`` is the ROS encoding (``16UC1``, ``mono16``, ``32FC1``) or a kind (``mm``,
    ``m``). ``depth_scale`` is how many stored units make a metre (5000 for TUM, 1000 for most
    drivers); None means the ROS convention of REP 118: millimetres for 16-bit, metres for float.

    * 16-bit without ``depth_scale``: returned as is (no copy).
    * otherwise ``mm = round(value * 1000 / depth_scale)`` (round half to even).
    * NaN, +-inf, negative values and values that would round to more than 65535 mm (65.535 m) become 0.

    Why 0 and not clipping: 0 is what every uint16 depth source (ROS drivers, TUM, Open3D) means by
    "invalid", while NaN cannot be stored in uint16 and a clipped 65535 would look like a real surface
    65 m away, which odometry and fusion would then trust. REP 118's -inf/+inf ("too close/too far")
    carry no usable distance either.
    """
    kind = str(encoding_or_kind).strip().lower()
    image = np.asarray(image)
    if kind in _INTEGER_DEPTH:
        if image.dtype.kind not in "ui":
            raise DecodeError(f"Depth declared {encoding_or_kind!r} (integer) holds {image.dtype} values.")
        if depth_scale is None and image.dtype == np.uint16:
            return image
        scale = MM_PER_M if depth_scale is None else _check_scale(depth_scale)
    elif kind in _FLOAT_DEPTH:
        if image.dtype.kind != "f":
            raise DecodeError(f"Depth declared {encoding_or_kind!r} (float) holds {image.dtype} values.")
        scale = 1.0 if depth_scale is None else _check_scale(depth_scale)
    else:
        raise DecodeError(
            f"Depth encoding {encoding_or_kind!r} is not supported; use 16UC1 / mono16 (integer units) "
            "or 32FC1 (float metres)."
        )
    return _units_to_mm(image, scale)


def _check_scale(depth_scale: float) -> float:
    scale = float(depth_scale)
    if not np.isfinite(scale) or scale <= 0:
        raise ExtractError(
            f"depth_scale must be a positive number of depth units per metre (5000 for TUM, 1000 for "
            f"millimetres), got {depth_scale!r}."
        )
    return scale


def _units_to_mm(image: np.ndarray, units_per_metre: float) -> np.ndarray:
    """``round(value * 1000 / units_per_metre)`` in float64, with unrepresentable depths set to 0."""
    with np.errstate(invalid="ignore", over="ignore"):
        mm = np.rint(image.astype(np.float64) * MM_PER_M / units_per_metre)
        valid = np.isfinite(mm) & (image >= 0) & (mm <= MAX_MM)
    return np.where(valid, mm, 0.0).astype(np.uint16)


# --------------------------------------------------------------------------------------------------
# Dispatch and helpers
# --------------------------------------------------------------------------------------------------


def decode_any(msg: Any, msgtype: str) -> np.ndarray:
    """Decode any image message croptrail supports, choosing the decoder from its type and format.

    Raw images come back as :func:`decode_image` gives them (depth in raw units, colour RGB);
    compressedDepth payloads as uint16 millimetres; other compressed images as RGB or grey.
    """
    if msgtype in IMAGE_TYPES:
        return decode_image(msg)
    if msgtype in COMPRESSED_TYPES:
        if "compresseddepth" in str(msg.format).lower():
            return decode_compressed_depth(msg)
        return decode_compressed(msg)
    raise DecodeError(
        f"Message type {msgtype!r} is not an image type croptrail decodes; use a sensor_msgs/msg/Image "
        "or sensor_msgs/msg/CompressedImage topic."
    )


def _where(msg: Any) -> str:
    """' (frame 'cam', stamp 12.5 s)' from a message header, so errors point at the offending message."""
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if header is None or stamp is None:
        return ""
    sec = getattr(stamp, "sec", getattr(stamp, "secs", 0))
    nsec = getattr(stamp, "nanosec", getattr(stamp, "nsecs", 0))
    return f" (frame {getattr(header, 'frame_id', '')!r}, stamp {int(sec) + int(nsec) * 1e-9:.9f} s)"
