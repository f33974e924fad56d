"""The RVL depth codec (Wilson, "Fast Lossless Depth Image Compression", ISS 2017), in numpy.

``compressed_depth_image_transport`` ("compressedDepth ... rvl") stores a 16-bit depth image as an RVL
block: ``uint32 cols, uint32 rows``, then RVL words. rosbags and rosbags-image do not decode it, so
croptrail does (:func:`decode_rvl`), and it encodes it too (:func:`encode_rvl`) so that the test suite
and the simulator can produce such payloads. This module knows bytes and arrays only, no ROS messages:
:mod:`stages.extract.decode` unwraps the message and its 12-byte header.

RVL stream: a sequence of variable-length integers, each split into 3-bit groups, least significant
group first, every group stored in a nibble whose bit 3 says "another group follows". Nibbles fill
32-bit little-endian words from the most significant nibble down; the last word is zero-padded. The
integers are, repeatedly: the length of a run of zero pixels, the length of the following run of
non-zero pixels, then one zig-zag coded delta per non-zero pixel (``(d << 1) ^ (d >> 31)``), the delta
being taken to the previous *non-zero* pixel of the whole image (it is not reset by zero runs).
"""

from __future__ import annotations

from typing import Any, Final

import numpy as np

from stages.extract.errors import DecodeError

__all__ = ["MAX_PIXELS", "as_uint8", "check_depth_u16", "decode_rvl", "encode_rvl"]

MAX_PIXELS: Final = 1 << 26
"""Refuse image sizes above 64 Mpixel (RVL, PNG, JPEG headers): a corrupt header would otherwise make us allocate
gigabytes before the decoder finds out that the data cannot fill them."""


_MAX_TOKEN_NIBBLES: Final = 11  # 33 bits: every value an encoder can write (< 2**32) fits
_CHUNK_TOKENS: Final = 8192


def encode_rvl(depth: np.ndarray) -> bytes:
    """Encode ``uint16 [H, W]`` as the RVL block of a compressedDepth payload: cols, rows, RVL words.

    The words are laid out as image_transport_plugins' ``RvlCodec::CompressRVL`` writes them (the tests
    check this bit for bit against a nibble-at-a-time transcription of that algorithm), preceded by the
    two uint32 its codec writes, so :func:`decode_rvl` and ROS subscribers read it back exactly.
    Fully vectorised: ~11 ms for a real 640x480 frame.
    """
    depth = check_depth_u16(depth)
    rows, cols = depth.shape
    tokens = _rvl_tokens_of(depth.reshape(-1))
    return np.array([cols, rows], dtype="<u4").tobytes() + _pack_nibbles(_vle_nibbles(tokens))


def decode_rvl(block: np.ndarray | bytes) -> np.ndarray:
    """Decode an RVL block (uint32 cols, uint32 rows, RVL words) into ``uint16 [rows, cols]``.

    Raises :class:`DecodeError` when the size is zero or absurd, when the stream ends before every
    pixel is decoded, or when its run lengths overshoot the image: the C decoder would read or write
    out of bounds on such input, so it is corrupt, not merely unusual.
    """
    block = as_uint8(block)
    if block.size < 8:
        raise DecodeError(f"RVL block of {block.size} bytes is shorter than its 8-byte size prefix: truncated.")
    cols, rows = (int(v) for v in np.frombuffer(block[:8].tobytes(), dtype="<u4"))
    if rows == 0 or cols == 0 or rows * cols > MAX_PIXELS:
        raise DecodeError(f"RVL block reports a size of {cols}x{rows} pixels: the payload is corrupt.")
    tokens = _vle_values(_unpack_nibbles(block[8:]))
    zeros, nonzeros, starts = _rvl_runs_of(tokens, rows * cols, cols, rows)
    return _rvl_pixels(tokens, zeros, nonzeros, starts, rows * cols).reshape(rows, cols)


def _rvl_tokens_of(flat: np.ndarray) -> np.ndarray:
    """The integer sequence RVL writes for an image: (zeros, nonzeros, deltas...) per run pair."""
    zeros, nonzeros = _runs(flat != 0)
    values = flat[flat != 0].astype(np.int64)
    delta = np.diff(values, prepend=0)
    zigzag = (delta << 1) ^ (delta >> 63)  # int64 twin of upstream's int32 zig-zag; same result here
    starts = 2 * np.arange(zeros.size) + (np.cumsum(nonzeros) - nonzeros)
    tokens = np.empty(2 * zeros.size + values.size, dtype=np.int64)
    is_count = np.zeros(tokens.size, dtype=bool)
    is_count[starts] = is_count[starts + 1] = True
    tokens[starts], tokens[starts + 1] = zeros, nonzeros
    tokens[~is_count] = zigzag
    return tokens


def _runs(nonzero: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lengths of alternating zero / non-zero runs, as (zeros[k], nonzeros[k]) pairs.

    Like the C encoder, the first zero run may be empty and, when the image ends in zeros, the last
    non-zero run is an explicit 0.
    """
    if nonzero.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    change = np.flatnonzero(nonzero[1:] != nonzero[:-1]) + 1
    lengths = np.diff(np.concatenate(([0], change, [nonzero.size])))
    if nonzero[0]:
        lengths = np.concatenate(([0], lengths))
    if lengths.size % 2:
        lengths = np.concatenate((lengths, [0]))
    return lengths[0::2], lengths[1::2]


def _vle_nibbles(tokens: np.ndarray) -> np.ndarray:
    """Split each token into 3-bit groups, low first, with bit 3 set on all but its last nibble."""
    count = np.ones(tokens.size, dtype=np.int64)
    for k in range(1, _MAX_TOKEN_NIBBLES):
        count += tokens >= (1 << (3 * k))
    offset = np.cumsum(count) - count
    nibbles = np.empty(int(count.sum()), dtype=np.uint8)
    index = np.arange(tokens.size)
    for k in range(int(count.max(initial=0))):
        index = index[count[index] > k]  # tokens that still have a k-th group; shrinks fast
        more = (count[index] > k + 1).astype(np.uint8) << 3
        nibbles[offset[index] + k] = ((tokens[index] >> (3 * k)) & 7).astype(np.uint8) | more
    return nibbles


def _pack_nibbles(nibbles: np.ndarray) -> bytes:
    """Fill little-endian 32-bit words from the top nibble down, zero-padding the last word."""
    padded = np.zeros(-(-nibbles.size // 8) * 8, dtype=np.uint8)
    padded[: nibbles.size] = nibbles
    pairs = (padded[0::2] << 4) | padded[1::2]  # bytes in nibble order: word byte 3, 2, 1, 0
    return pairs.reshape(-1, 4)[:, ::-1].tobytes()


def _unpack_nibbles(stream: np.ndarray) -> np.ndarray:
    """The nibbles of an RVL word stream in coding order (inverse of :func:`_pack_nibbles`)."""
    usable = stream[: stream.size - stream.size % 4]  # a partial word cannot come from an encoder
    ordered = usable.reshape(-1, 4)[:, ::-1].reshape(-1)
    nibbles = np.empty(ordered.size * 2, dtype=np.uint8)
    nibbles[0::2] = ordered >> 4
    nibbles[1::2] = ordered & 0xF
    return nibbles


def _vle_values(nibbles: np.ndarray) -> np.ndarray:
    """Reassemble variable-length integers from nibbles; an unterminated tail is dropped.

    Vectorised per nibble position rather than per value: first the low group of every value, then
    the second group of the values that have one, and so on (at most 11 passes, over ever fewer values).
    """
    ends = np.flatnonzero(nibbles < 8)
    if ends.size == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.empty_like(ends)
    starts[0], starts[1:] = 0, ends[:-1] + 1
    length = ends - starts + 1
    longest = int(length.max())
    if longest > _MAX_TOKEN_NIBBLES:
        raise DecodeError("RVL stream holds a value longer than 33 bits: the payload is corrupt.")
    values = (nibbles[starts] & 7).astype(np.int64)
    index = np.flatnonzero(length > 1)
    for k in range(1, longest):
        if k > 1:
            index = index[length[index] > k]
        values[index] |= (nibbles[starts[index] + k] & 7).astype(np.int64) << (3 * k)
    return values


def _rvl_runs_of(
    tokens: np.ndarray, num_pixels: int, cols: int, rows: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Find the (zeros, nonzeros) count pairs and their token positions.

    Where a pair sits depends on the previous pair's non-zero count, so this walk is inherently
    sequential: it is the decoder's one Python loop, one iteration per run pair (a few thousand on
    real depth frames, up to num_pixels / 2 on salt-and-pepper noise). To keep the iteration cheap it
    only hops from pair to pair to the end of the tokens (past the last pair there are at most seven
    zero tokens of word padding, i.e. empty pairs); the counts are then gathered and checked against
    the image size with numpy. It reads a list, one stretch at a time, because indexing a list is
    several times faster than indexing an ndarray.
    """
    starts: list[int] = []
    pos, n_tokens = 0, tokens.size
    base, stop, chunk = 0, 0, []
    while pos + 1 < n_tokens:
        if pos + 1 >= stop:  # list-ify the stretch of tokens the walk has reached
            base, stop = pos, min(n_tokens, pos + _CHUNK_TOKENS)
            chunk = tokens[base:stop].tolist()
        starts.append(pos)
        pos += 2 + chunk[pos + 1 - base]
    first = np.array(starts, dtype=np.int64)
    zeros, nonzeros = tokens[first], tokens[first + 1]
    covered = np.cumsum(zeros + nonzeros)
    last = int(np.searchsorted(covered, num_pixels))  # the pair that completes the image
    if last == covered.size:
        done = int(covered[-1]) if covered.size else 0
        raise DecodeError(f"RVL stream for {cols}x{rows} pixels ends after {done} of them: truncated.")
    if covered[last] != num_pixels:
        raise DecodeError(
            f"RVL stream's runs cover {int(covered[last])} pixels of a {cols}x{rows} image: the payload is corrupt."
        )
    if first[last] + 2 + nonzeros[last] > n_tokens:
        raise DecodeError(f"RVL stream for {cols}x{rows} pixels ends inside its last run of values: truncated.")
    return zeros[: last + 1], nonzeros[: last + 1], first[: last + 1]


def _rvl_pixels(
    tokens: np.ndarray, zeros: np.ndarray, nonzeros: np.ndarray, starts: np.ndarray, num_pixels: int
) -> np.ndarray:
    """Scatter the zig-zag deltas, summed into values, into the non-zero runs."""
    end = int(starts[-1] + 2 + nonzeros[-1])
    is_count = np.zeros(end, dtype=bool)
    is_count[starts] = is_count[starts + 1] = True
    zigzag = tokens[:end][~is_count]
    delta = (zigzag >> 1) ^ -(zigzag & 1)
    values = (np.cumsum(delta) & 0xFFFF).astype(np.uint16)  # uint16 wrap-around, as in the C decoder
    mask = np.repeat(np.tile(np.array([False, True]), zeros.size), np.column_stack((zeros, nonzeros)).reshape(-1))
    out = np.zeros(num_pixels, dtype=np.uint16)
    out[mask] = values
    return out


def check_depth_u16(depth: np.ndarray) -> np.ndarray:
    """``depth`` as a contiguous, non-empty ``uint16 [H, W]`` array, or ValueError (encoders only take that)."""
    depth = np.asarray(depth)
    if depth.dtype != np.uint16 or depth.ndim != 2 or 0 in depth.shape:
        raise ValueError(f"expected a non-empty uint16 [H, W] depth image, got {depth.dtype} of shape {depth.shape}")
    return np.ascontiguousarray(depth)


def as_uint8(data: Any) -> np.ndarray:
    """A flat uint8 view of a payload (rosbags gives ndarrays; bytes and lists are accepted too)."""
    if isinstance(data, np.ndarray):
        flat = data.reshape(-1)
        return flat if flat.dtype == np.uint8 else np.ascontiguousarray(flat).view(np.uint8)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:
        return np.asarray(data, dtype=np.uint8)
