"""The information (inverse covariance) of an RGB-D estimate: how well the two images pin each direction down.

Open3D's ``compute_odometry_information_matrix`` gives the depth term's ``sum J^T J`` over every
full-resolution correspondence (point-to-point Jacobians, ``[rotation, translation]``, left perturbation of
``T_cj_ci`` in camera j). It knows nothing of colour, so on a flat textured plane, where hybrid odometry
locks on the texture, it would call the in-plane slide unobservable and leave it to the wheels; the
photometric term's ``sum J^T J`` (grey gradient x projection x motion Jacobians, on the gate's samples) is
added here for the photometric methods.

Each term is normalised per sample and scaled by the measured residual (the estimate's own inlier RMSE and
grey RMSE) and by ``graph.effective_samples``: real depth noise is spatially correlated, so the
``~10^5`` pixels of a pair are worth far fewer independent measurements. Floors (``graph.min_sigma_*``)
keep one factor from ever claiming sub-``min_sigma`` certainty.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from stages.refine.config import GateConfig, RefineConfig
from stages.refine.frames import Frame
from stages.refine.quality import Quality

#: Floors of the measured residual scales (m, grey 0..1): a perfect fit must not claim infinite certainty.
MIN_DEPTH_RMSE = 0.001
MIN_GREY_RMSE = 0.004
#: Sigma (m, rad) of a direction the images do not constrain at all.
UNCONSTRAINED_SIGMA = 1.0


def photometric_information(
    source: Frame, target: Frame, T: NDArray[np.float64], K: NDArray[np.float64], gate: GateConfig
) -> tuple[NDArray[np.float64] | None, int]:
    """``(sum J^T J of the grey residual, samples)`` at the gate's samples that land on matching depth."""
    if len(source.gate_points) == 0:
        return None, 0
    p = source.gate_points @ T[:3, :3].T + T[:3, 3]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    h, w = target.depth.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * x / z + K[0, 2]
        v = K[1, 1] * y / z + K[1, 2]
    ok = (z > 1e-6) & (u >= 1) & (u <= w - 2) & (v >= 1) & (v <= h - 2)
    if ok.sum() < 10:
        return None, 0
    ui, vi = np.rint(u[ok]).astype(np.intp), np.rint(v[ok]).astype(np.intp)
    z_dst = target.depth[vi, ui]
    match = (z_dst > 0) & (np.abs(z_dst - z[ok]) < gate.inlier_depth)
    if match.sum() < 10:
        return None, 0
    ui, vi = ui[match], vi[match]
    x, y, z = x[ok][match], y[ok][match], z[ok][match]
    g = target.grey
    gu = 0.5 * (g[vi, ui + 1] - g[vi, ui - 1])
    gv = 0.5 * (g[vi + 1, ui] - g[vi - 1, ui])
    # d(u,v)/d(point) for the pinhole, then d(point)/d(xi) = [-[p]x, I] for a left perturbation
    du = np.stack([K[0, 0] / z, np.zeros_like(z), -K[0, 0] * x / z**2], axis=-1)
    dv = np.stack([np.zeros_like(z), K[1, 1] / z, -K[1, 1] * y / z**2], axis=-1)
    dg_dp = gu[:, None] * du + gv[:, None] * dv  # [n, 3]
    pts = np.stack([x, y, z], axis=-1)
    J = np.concatenate([np.cross(pts, dg_dp), dg_dp], axis=-1)  # [n, 6]: (-[p]x)^T g = p x g
    return J.T @ J, int(len(J))


def estimate_covariance(
    info_geometric: NDArray[np.float64],
    info_photometric: NDArray[np.float64] | None,
    n_photometric: int,
    q: Quality,
    config: RefineConfig,
) -> NDArray[np.float64] | None:
    """6x6 covariance of the estimate (camera frame, ``[rotation, translation]``), or None when unconstrained."""
    n_geometric = float(info_geometric[3, 3])  # point-to-point: the translation block sums I per correspondence
    eff = config.graph.effective_samples
    info = np.zeros((6, 6))
    if n_geometric > 0:
        sigma_d = max(float(q.rmse) if np.isfinite(q.rmse) else config.gate.depth_sigma, MIN_DEPTH_RMSE)
        info += eff * info_geometric / n_geometric / sigma_d**2
    if info_photometric is not None and n_photometric > 0:
        sigma_g = max(
            float(q.photometric) if np.isfinite(q.photometric) else config.gate.intensity_sigma, MIN_GREY_RMSE
        )
        info += eff * info_photometric / n_photometric / sigma_g**2
    if not np.isfinite(info).all() or not np.any(info):
        return None
    floor = np.diag(
        [np.radians(config.graph.min_sigma_rotation_deg) ** 2] * 3 + [config.graph.min_sigma_translation**2] * 3
    )
    # a direction the images do not constrain gets a sigma of ~1 m / 1 rad (no weight), not an infinite one
    values, vectors = np.linalg.eigh(0.5 * (info + info.T))
    values = np.maximum(values, 1.0 / UNCONSTRAINED_SIGMA**2)
    cov = (vectors / values) @ vectors.T + floor
    return cov if np.isfinite(cov).all() else None
