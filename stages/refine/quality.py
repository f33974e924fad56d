"""Quality of a camera motion for a frame pair, and the gate that accepts an estimate or falls back.

The quality is computed by croptrail itself (Open3D's odometry reports no usable success flag on every
path), the same way for the estimate and for the prior, so that the two can be compared: the source
frame's depth samples are moved by ``T_cj_ci`` into the target camera and compared with the target's
depth (nearest pixel) and grey value (bilinear, after an affine brightness fit that absorbs exposure
changes).

- ``fitness``: fraction of the source samples that land inside the target on depth within ``inlier_depth``;
- ``rmse``: RMS depth residual of those inliers (m);
- ``photometric``: RMS grey residual of the inliers after the brightness fit;
- ``cost``: mean truncated-quadratic cost (3 sigma) of depth and grey residuals over every sample that
  lands on valid target depth: lower is a better explanation of the two images.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from data_schema.geometry import invert
from data_schema.spec import STATUS_NAMES
from stages.refine.config import GateConfig
from stages.refine.frames import Frame

#: ``pair/status`` codes of poses.zarr (index = code; the names are the contract's, data_schema.spec).
REFINED, FALLBACK_QUALITY, FALLBACK_JUMP, FALLBACK_INPUT, FALLBACK_FAILED, PRUNED = range(len(STATUS_NAMES))
#: ``pair/flags`` bits of poses.zarr (named in data_schema.spec.FLAG_NAMES).
FLAG_IMU, FLAG_KISS, FLAG_NO_WHEEL, FLAG_RETRY = 1, 2, 4, 8

_TRUNCATE = 9.0  # (3 sigma)^2


@dataclass(frozen=True)
class Quality:
    fitness: float
    rmse: float
    photometric: float
    cost: float

    @staticmethod
    def invalid() -> Quality:
        return Quality(0.0, float("nan"), float("nan"), float("inf"))


def quality(source: Frame, target: Frame, T: NDArray[np.float64], K: NDArray[np.float64], gate: GateConfig) -> Quality:
    n = len(source.gate_points)
    if n == 0:
        return Quality.invalid()
    p = source.gate_points @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    h, w = target.depth.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * p[:, 0] / z + K[0, 2]
        v = K[1, 1] * p[:, 1] / z + K[1, 2]
    inside = (z > 1e-6) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    if not inside.any():
        return Quality.invalid()
    u, v, z, g_src = u[inside], v[inside], z[inside], source.gate_grey[inside]
    z_dst = target.depth[np.rint(v).astype(np.intp), np.rint(u).astype(np.intp)]
    on_depth = z_dst > 0
    if on_depth.sum() < 10:
        return Quality.invalid()
    u, v, z, z_dst, g_src = u[on_depth], v[on_depth], z[on_depth], z_dst[on_depth], g_src[on_depth]
    dz = z_dst - z
    g_dst = bilinear(target.grey, u, v)
    inlier = np.abs(dz) < gate.inlier_depth
    n_in = int(inlier.sum())
    if n_in < 10:
        return Quality(n_in / n, float("nan"), float("nan"), _TRUNCATE * 2)
    a, b = brightness_fit(g_src[inlier], g_dst[inlier])
    dg = g_dst - (a * g_src + b)
    cost = np.minimum((dz / gate.depth_sigma) ** 2, _TRUNCATE) + np.minimum((dg / gate.intensity_sigma) ** 2, _TRUNCATE)
    cost[~inlier] = 2 * _TRUNCATE
    return Quality(
        fitness=n_in / n,
        rmse=float(np.sqrt(np.mean(dz[inlier] ** 2))),
        photometric=float(np.sqrt(np.mean(dg[inlier] ** 2))),
        cost=float(cost.mean()),
    )


def deviation(T: NDArray[np.float64], T_prior: NDArray[np.float64]) -> tuple[float, float]:
    """(translation m, rotation deg) of ``inv(T_prior) @ T``."""
    D = invert(T_prior) @ T
    return float(np.linalg.norm(D[:3, 3])), float(np.degrees(Rotation.from_matrix(D[:3, :3]).magnitude()))


def decide(q_est: Quality, q_prior: Quality, distance: float, gate: GateConfig, use_prior: bool = True) -> int:
    """The pre-filter: REFINED, or the reason for leaving the estimate out of the graph.

    Low fitness (overlap) rejects only where the prior overlaps better: on a wide baseline the true motion may
    leave little overlap. ``distance`` is the Mahalanobis distance of the estimate from the prior under the
    prior's (and the estimate's) noise model; beyond the chi-square bound of ``gate.prior_tail`` (6 dof) the
    estimate is a gross failure. ``use_prior=False`` (no wheel odometry for this pair) skips the comparisons with the
    prior: only the estimate's own fitness decides.
    """
    if not np.isfinite(q_est.cost):
        return FALLBACK_QUALITY
    # little overlap is no reason to reject on a wide baseline, as long as the estimate overlaps better than the prior
    if q_est.fitness < gate.min_fitness and not (use_prior and q_est.fitness > q_prior.fitness):
        return FALLBACK_QUALITY
    if not use_prior:
        return REFINED
    if np.isfinite(distance) and distance > prior_bound(gate.prior_tail):
        return FALLBACK_JUMP
    if np.isfinite(q_prior.cost) and q_est.cost > (1.0 + gate.cost_tolerance) * q_prior.cost:
        return FALLBACK_QUALITY
    return REFINED


def prior_bound(tail: float) -> float:
    """Mahalanobis distance (6 dof) exceeded with probability ``tail`` by an estimate the prior's noise model
    explains."""
    from scipy.stats import chi2

    return float(np.sqrt(chi2.isf(tail, 6)))


def brightness_fit(src: NDArray[np.float32], dst: NDArray[np.float32]) -> tuple[float, float]:
    """Least-squares gain and offset ``dst ~ a src + b``; identity when the source has no contrast."""
    s = src.astype(np.float64)
    d = dst.astype(np.float64)
    var = s.var()
    if var < 1e-8:
        return 1.0, float(d.mean() - s.mean())
    a = float(np.mean((s - s.mean()) * (d - d.mean())) / var)
    a = float(np.clip(a, 0.5, 2.0))  # an exposure change, not an arbitrary remapping
    return a, float(d.mean() - a * s.mean())


def bilinear(image: NDArray[np.float32], u: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    h, w = image.shape
    u0 = np.clip(np.floor(u).astype(np.intp), 0, w - 2)
    v0 = np.clip(np.floor(v).astype(np.intp), 0, h - 2)
    fu, fv = u - u0, v - v0
    top = image[v0, u0] * (1 - fu) + image[v0, u0 + 1] * fu
    bottom = image[v0 + 1, u0] * (1 - fu) + image[v0 + 1, u0 + 1] * fu
    return top * (1 - fv) + bottom * fv
