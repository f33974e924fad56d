"""Gyro-integrated rotation between camera frames: a cross-check and (optionally) the prior's rotation.

The gyro measures the body rate in the IMU frame; ``R_base_imu`` (from the raw group's ``T_base_imu``)
turns it into the base frame. Orientation is integrated on SO(3) sample by sample (midpoint rule) and
interpolated at camera stamps with scipy's Slerp, never with hand-written quaternion code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp


@dataclass(frozen=True)
class GyroTrack:
    """Base orientation ``R_base0_base(t)`` integrated from the gyro, relative to its first sample."""

    t_ns: NDArray[np.int64]
    orientation: Rotation

    def covers(self, stamp_ns: NDArray[np.int64]) -> NDArray[np.bool_]:
        covered: NDArray[np.bool_] = (stamp_ns >= self.t_ns[0]) & (stamp_ns <= self.t_ns[-1])
        return covered

    def relative(self, stamp_i: NDArray[np.int64], stamp_j: NDArray[np.int64]) -> NDArray[np.float64]:
        """``R_base_i_base_j`` for each pair of stamps (inside the coverage), ``[n, 3, 3]``."""
        rel = (self.t_ns - self.t_ns[0]) * 1e-9
        slerp = Slerp(rel, self.orientation)
        clip = (rel[0], rel[-1])
        Ri = slerp(np.clip((stamp_i - self.t_ns[0]) * 1e-9, *clip))
        Rj = slerp(np.clip((stamp_j - self.t_ns[0]) * 1e-9, *clip))
        R_ij: NDArray[np.float64] = (Ri.inv() * Rj).as_matrix()
        return R_ij


def integrate_gyro(
    stamp_ns: NDArray[np.int64], angular_velocity: NDArray[np.float64], T_base_imu: NDArray[np.float64] | None
) -> GyroTrack | None:
    """The orientation track, or None when there are fewer than two usable samples."""
    t = np.asarray(stamp_ns, dtype=np.int64)
    w = np.asarray(angular_velocity, dtype=np.float64)
    ok = np.isfinite(w).all(axis=1)
    t, w = t[ok], w[ok]
    if len(t) < 2:
        return None
    order = np.argsort(t, kind="stable")
    t, w = t[order], w[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, w = t[keep], w[keep]
    if len(t) < 2:
        return None
    R_bi = np.eye(3) if T_base_imu is None else np.asarray(T_base_imu, dtype=np.float64)[:3, :3]
    w_base = w @ R_bi.T
    dt = np.diff(t) * 1e-9
    steps = Rotation.from_rotvec(0.5 * (w_base[1:] + w_base[:-1]) * dt[:, None])
    # Body-frame rates compose on the right: R(t+dt) = R(t) Exp(w dt). A cumulative product of ~200 Hz
    # samples over a recording is short enough for a plain loop over scipy Rotations in chunks.
    mats = np.empty((len(t), 3, 3))
    mats[0] = np.eye(3)
    step_m = steps.as_matrix()
    for k in range(len(step_m)):
        mats[k + 1] = mats[k] @ step_m[k]
    return GyroTrack(t, Rotation.from_matrix(mats))


def camera_rotation(R_base_i_base_j: NDArray[np.float64], T_base_camera: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation part of ``T_cj_ci`` (paper Eq. 1) from the base rotation between the two frames."""
    R_e = T_base_camera[:3, :3]
    R_cj_ci: NDArray[np.float64] = np.einsum("ji,njk,kl->nil", R_e, np.swapaxes(R_base_i_base_j, -1, -2), R_e)
    return R_cj_ci
