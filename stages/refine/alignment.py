"""GT-free alignment quality: how well a pose source moves one real frame onto another.

Reference poses carry millimetres of error of their own (motion-capture calibration, KinectFusion), and a
user's own bags have none at all, so the primary measure of a pose source is how well it *aligns the
frames*: frame i's depth is back-projected, moved by the source's ``T_cj_ci`` into camera j and compared
with frame j there.

- depth residual: median of ``|z_j(measured at the projected pixel) - z_projected|`` over the source
  samples that land on valid target depth (occlusions and flying pixels are outliers, hence the median);
- photometric residual: median of ``|g_j - (a g_i + b)|`` at the same samples, grey in 0..1, after a
  least-squares gain/offset fit that absorbs auto-exposure changes.

Both are computed at full resolution on a pixel stride. They bottom out at the sensor's own noise, so the
absolute value of the reference poses' residual is the floor a perfect trajectory would reach.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from stages.refine.quality import bilinear, brightness_fit

#: Samples whose depth residual exceeds this are occlusions / disocclusions, not misalignment (m): they are
#: counted out of the photometric fit but kept in the depth median (which is robust to them).
OCCLUSION_M = 0.1


@dataclass(frozen=True)
class Residual:
    depth_m: float  # median |depth residual|, m (NaN: too little overlap)
    photometric: float  # median |grey residual| after the gain/offset fit (NaN: too little overlap)
    overlap: float  # fraction of source samples that land on valid target depth


def pair_residual(
    depth_i: NDArray[np.float32],
    grey_i: NDArray[np.float32],
    depth_j: NDArray[np.float32],
    grey_j: NDArray[np.float32],
    K: NDArray[np.float64],
    T_cj_ci: NDArray[np.float64],
    stride: int = 2,
) -> Residual:
    """Alignment residual of one frame pair under the camera motion ``T_cj_ci`` (depth in metres, 0 = none)."""
    if not np.isfinite(T_cj_ci).all():
        return Residual(float("nan"), float("nan"), 0.0)
    h, w = depth_i.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    z = depth_i[v, u].astype(np.float64)
    keep = z > 0
    if keep.sum() < 50:
        return Residual(float("nan"), float("nan"), 0.0)
    u, v, z = u[keep], v[keep], z[keep]
    g_src = grey_i[v, u].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    p = np.stack([x, y, z], axis=-1) @ T_cj_ci[:3, :3].T + T_cj_ci[:3, 3]
    zp = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        up = K[0, 0] * p[:, 0] / zp + K[0, 2]
        vp = K[1, 1] * p[:, 1] / zp + K[1, 2]
    inside = (zp > 1e-6) & (up >= 0) & (up <= w - 1) & (vp >= 0) & (vp <= h - 1)
    if inside.sum() < 50:
        return Residual(float("nan"), float("nan"), float(inside.mean()))
    up, vp, zp, g_src = up[inside], vp[inside], zp[inside], g_src[inside]
    z_dst = depth_j[np.rint(vp).astype(np.intp), np.rint(up).astype(np.intp)].astype(np.float64)
    on = z_dst > 0
    overlap = float(on.sum() / len(z))
    if on.sum() < 50:
        return Residual(float("nan"), float("nan"), overlap)
    dz = z_dst[on] - zp[on]
    g_dst = bilinear(grey_j, up[on], vp[on])
    g_src = g_src[on]
    visible = np.abs(dz) < OCCLUSION_M
    photometric = float("nan")
    if visible.sum() >= 50:
        a, b = brightness_fit(g_src[visible], g_dst[visible])
        photometric = float(np.median(np.abs(g_dst[visible] - (a * g_src[visible] + b))))
    return Residual(float(np.median(np.abs(dz))), photometric, overlap)


def pairs_to_measure(n_frames: int, gap: int, at_most: int) -> NDArray[np.intp]:
    """Source frames i of the pairs (i, i + gap) to measure: all of them, or ``at_most`` evenly spread."""
    count = n_frames - gap
    if count <= 0:
        return np.zeros(0, np.intp)
    if count <= at_most:
        return np.arange(count, dtype=np.intp)
    return np.unique(np.linspace(0, count - 1, at_most).round().astype(np.intp))
