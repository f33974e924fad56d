"""Encoding of the registration cache (``registration.zarr``) and a reader for it, in numpy.

``shift`` is int16 fixed point: stored value × ``scale_factor`` = pixels, ``SHIFT_INVALID`` (-32768) =
invalid. Why not float16: float16 keeps 11 significant bits, so shifts of 128–256 px are rounded to
0.125 px steps (errors up to 0.0625 px) and 256–512 px to 0.25 px. Fixed point spends the same two
bytes on a uniform step. The step is the smallest power of two for which every shift that stays
inside the image fits (``|Δ| < max(W, H) - 0.5``): 1/32 px at 640x480 (error <= 1/64 px), 1/64 px at
320x240. A power of two makes decoding exact in float32. ``scale_factor`` follows the CF convention,
so CF-aware readers decode it by themselves.

``target_depth`` is uint16 millimetres like ``raw/depth`` (0 = invalid or unknown): a uniform 0.5 mm
rounding error to 65 m, where float16 metres would round by up to 1 mm from 2 m and 2 mm from 4 m.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from data_schema.errors import StoreError
from data_schema.spec import SHIFT_INVALID

_INT16_MAX = 32767
#: Finest fixed-point step used (1/256 px): finer buys nothing against float32 Δ computation noise.
FINEST_SCALE_LOG2 = 8


def shift_scale(width: int, height: int) -> float:
    """The fixed-point step (px per stored unit) for images of this size: a power of two."""
    largest = max(int(width), int(height)) - 0.5  # |Δ| of a valid pixel stays below this
    k = min(FINEST_SCALE_LOG2, math.floor(math.log2(_INT16_MAX / largest)))
    return 2.0**-k


def encode_shift(shift: NDArray[np.floating[Any]], scale: float) -> NDArray[np.int16]:
    """float (du, dv), NaN = invalid -> int16 fixed point (round half to even), SHIFT_INVALID = invalid."""
    s = np.asarray(shift, dtype=np.float64)
    valid = np.isfinite(s).all(axis=-1, keepdims=True)
    q = np.rint(np.where(valid, s, 0.0) / scale)
    if np.abs(q).max(initial=0) > _INT16_MAX:
        worst = float(np.abs(np.where(valid, s, 0.0)).max())
        raise StoreError(
            f"a shift of {worst:.1f} px does not fit the fixed-point range ±{_INT16_MAX * scale:.1f} px of this image "
            "size; a valid shift never leaves the image, so the shift matrix is wrong."
        )
    out = q.astype(np.int16)
    out[~np.broadcast_to(valid, out.shape)] = SHIFT_INVALID
    return out


def decode_shift(stored: NDArray[np.int16], scale: float) -> NDArray[np.float32]:
    """int16 fixed point -> float32 pixels, NaN where invalid (both components together)."""
    q = np.asarray(stored)
    out = q.astype(np.float32)
    out *= np.float32(scale)  # a power of two: exact
    out[(q[..., 0] == SHIFT_INVALID) | (q[..., 1] == SHIFT_INVALID)] = np.nan  # (4x faster than .any(axis=-1))
    return out


def encode_depth(depth_m: NDArray[np.floating[Any]]) -> NDArray[np.uint16]:
    """Metres (<= 0 or non-finite = unknown) -> uint16 millimetres, 0 = unknown, clipped at 65.535 m."""
    d = np.asarray(depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    mm = np.clip(np.rint(np.where(ok, d, 0.0) * 1000.0), 1, 65535)
    return np.where(ok, mm, 0).astype(np.uint16)


def decode_depth(stored: NDArray[np.uint16]) -> NDArray[np.float32]:
    """uint16 millimetres -> float32 metres (0 stays 0 = unknown)."""
    return np.asarray(stored).astype(np.float32) * np.float32(0.001)


def read_pairs(group: Any, sample: int | slice) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Decoded ``(shift [..., pair, H, W, 2] px, target_depth [..., pair, H, W] m)`` of one sample (or a slice)
    of a ``registration.zarr/<source>/<spacing>`` group."""
    try:
        scale = float(group["shift"].attrs["scale_factor"])
    except KeyError:
        raise StoreError(
            f"{group.store_path if hasattr(group, 'store_path') else group}: the shift array has no 'scale_factor' attribute; "
            "the registration store is damaged or from another tool. Re-run `croptrail register`."
        ) from None
    return decode_shift(group["shift"][sample], scale), decode_depth(group["target_depth"][sample])
