"""Trajectory metrics: RPE of the relative camera motion, ATE after alignment, reprojection error in pixels.

RPE is measured on the camera motion of paper Eq. 1 (``T_cj_ci``), the quantity registration consumes,
so its translation part is directly the error of the registered 3-D points; ATE is measured on the
``T_odom_base`` positions after a rigid (Umeyama, no scale) alignment, as ``evo_ape`` does on the TUM files.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from data_schema.geometry import invert, relative_camera_motion


def camera_motions(
    T_odom_base: NDArray[np.float64], T_base_camera: NDArray[np.float64], gap: int
) -> NDArray[np.float64]:
    """``T_c(i+gap)_ci`` for every i, ``[n-gap, 4, 4]``."""
    if len(T_odom_base) <= gap:
        return np.zeros((0, 4, 4))
    return relative_camera_motion(T_base_camera, T_odom_base[:-gap], T_odom_base[gap:])


def rpe(
    estimate: NDArray[np.float64], reference: NDArray[np.float64], T_base_camera: NDArray[np.float64], gap: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per pair (i, i+gap): translation error (m) and rotation error (deg) of the estimate's camera motion."""
    E = invert(camera_motions(reference, T_base_camera, gap)) @ camera_motions(estimate, T_base_camera, gap)
    t_err = np.full(len(E), np.nan)
    r_err = np.full(len(E), np.nan)
    ok = np.isfinite(E).all(axis=(1, 2))
    if ok.any():
        t_err[ok] = np.linalg.norm(E[ok, :3, 3], axis=1)
        r_err[ok] = np.degrees(Rotation.from_matrix(E[ok, :3, :3]).magnitude())
    return t_err, r_err


def stats(values: NDArray[np.float64]) -> dict[str, float | int | None]:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "mean": None, "median": None, "p95": None, "max": None}
    return {
        "n": int(v.size),
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "p95": float(np.percentile(v, 95)),
        "max": float(v.max()),
    }


def ate(estimate: NDArray[np.float64], reference: NDArray[np.float64]) -> dict[str, float | int | None]:
    """Position error after the best rigid alignment of the estimate onto the reference (Umeyama 1991)."""
    p, q = estimate[:, :3, 3], reference[:, :3, 3]
    ok = np.isfinite(p).all(axis=1) & np.isfinite(q).all(axis=1)
    p, q = p[ok], q[ok]
    if len(p) < 2:
        return stats(np.zeros(0)) | {"rmse": None}
    mp, mq = p.mean(axis=0), q.mean(axis=0)
    U, _, Vt = np.linalg.svd((q - mq).T @ (p - mp))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ S @ Vt
    err = np.linalg.norm(q - ((p - mp) @ R.T + mq), axis=1)
    return stats(err) | {"rmse": float(np.sqrt(np.mean(err**2)))}


def reprojection_px(
    points_i: NDArray[np.float32],
    K: NDArray[np.float64],
    T_estimate: NDArray[np.float64],
    T_reference: NDArray[np.float64],
) -> float:
    """Mean pixel distance between camera-i points projected into camera j with the estimate and the reference."""
    if len(points_i) == 0:
        return float("nan")
    p = points_i.astype(np.float64)
    a = p @ T_estimate[:3, :3].T + T_estimate[:3, 3]
    b = p @ T_reference[:3, :3].T + T_reference[:3, 3]
    ok = (a[:, 2] > 1e-6) & (b[:, 2] > 1e-6)
    if not ok.any():
        return float("nan")
    ua = (a[ok, :2] / a[ok, 2:3]) * [K[0, 0], K[1, 1]]
    ub = (b[ok, :2] / b[ok, 2:3]) * [K[0, 0], K[1, 1]]
    return float(np.linalg.norm(ua - ub, axis=1).mean())
