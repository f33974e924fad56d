"""Noise models of the factor graph: the wheel odometry of a pair, the gyro's rotation, an RGB-D estimate.

Every covariance here is 6x6 in GTSAM's Pose3 tangent order ``[rotation (rad), translation (m)]`` and
is the covariance of a *right* perturbation of the relative pose ``T_a_b = inv(X_a) X_b`` (GTSAM's
``BetweenFactorPose3`` convention) of the frames it names (base or camera). ``adjoint`` moves a
covariance between frames rigidly attached to each other (camera <-> base through ``T_base_camera``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from stages.refine.config import ImuConfig, WheelNoise

#: ROS convention: a covariance whose first entry is -1 means "this quantity is not provided".
ROS_UNKNOWN = -1.0


def adjoint(T: NDArray[np.floating[Any]]) -> NDArray[np.float64]:
    """Adjoint of a rigid transform in ``[rotation, translation]`` order: ``T Exp(x) inv(T) = Exp(Ad_T x)``."""
    R, t = T[:3, :3], T[:3, 3]
    skew = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew @ R
    return A


def to_camera(cov_base: NDArray[np.float64], T_base_camera: NDArray[np.float64]) -> NDArray[np.float64]:
    """A base-frame relative-pose covariance as the covariance of the camera's relative pose.

    ``T_ci_cj = inv(E) T_bi_bj E``: a right perturbation ``Exp(x)`` of ``T_bi_bj`` becomes
    ``Exp(Ad_inv(E) x)`` of ``T_ci_cj``.
    """
    A = adjoint(np.linalg.inv(T_base_camera))
    return A @ cov_base @ A.T


def to_base(cov_camera: NDArray[np.float64], T_base_camera: NDArray[np.float64]) -> NDArray[np.float64]:
    A = adjoint(T_base_camera)
    return A @ cov_camera @ A.T


def wheel_covariance(T_bi_bj: NDArray[np.float64], seconds: float, noise: WheelNoise) -> NDArray[np.float64]:
    """Covariance of a wheel-odometry relative pose from the params noise model.

    Along-track error grows with the distance (wheel-radius error, slip), with time (slip while
    turning, creep) and with the speed times the camera-odometry stamp offset; lateral error is a
    fraction of it; yaw error grows with the turned angle (skid-steer scrub, and the turn rate times
    the stamp offset), the distance and the time. Planar wheel odometry does not observe height, roll
    or pitch: those get the loose ``unobserved_*`` sigmas per metre, floored, so the RGB-D and gyro
    factors decide them.
    """
    d = float(np.linalg.norm(T_bi_bj[:3, 3]))
    dt = max(float(seconds), 0.0)
    angle = float(Rotation.from_matrix(T_bi_bj[:3, :3]).magnitude())
    # a stamp offset between camera and odometry shifts the pair's motion by (rate x offset)
    sync = noise.sync_error_s / dt if dt > 0 else 0.0
    along = noise.translation_floor + noise.translation_per_m * d + noise.translation_per_s * dt + sync * d
    lateral = noise.translation_floor + noise.lateral_ratio * (along - noise.translation_floor)
    yaw = (
        np.radians(noise.rotation_floor_deg)
        + (noise.rotation_fraction + sync) * angle
        + np.radians(noise.rotation_per_m_deg) * d
        + np.radians(noise.rotation_per_s_deg) * dt
    )
    tilt, vertical = _planar_sigmas(d, angle, noise)
    sigma = np.array([tilt, tilt, yaw, along, lateral, vertical])
    # the along-track axis is the direction of travel where the robot moves, else base x
    axis = T_bi_bj[:3, 3] / d if d > 1e-6 else np.array([1.0, 0.0, 0.0])
    R_track = _frame_with_x(axis)
    cov = np.diag(sigma**2)
    cov[3:, 3:] = R_track @ cov[3:, 3:] @ R_track.T
    return cov


def _planar_sigmas(distance: float, angle: float, noise: WheelNoise) -> tuple[float, float]:
    """(roll/pitch rad, height m) sigmas of a ground robot's step: it stays on the ground, so these change only as
    much as the terrain's bumps and tilt allow over the distance driven (``unobserved_*`` per metre, floored)."""
    tilt = (
        np.radians(noise.rotation_floor_deg)
        + np.radians(noise.unobserved_rotation_per_m_deg) * distance
        + noise.rotation_fraction * angle
    )
    vertical = noise.translation_floor + noise.unobserved_translation_per_m * distance
    return float(tilt), float(vertical)


def with_planar_motion(
    cov: NDArray[np.float64], T_bi_bj: NDArray[np.float64], noise: WheelNoise
) -> NDArray[np.float64]:
    """A wheel step's covariance from the odometry messages, fused with the planar-motion constraint.

    Planar odometry publishes height, roll and pitch as unknown (ROS: a variance of ~1e6), and taken as is such a
    factor leaves them free: a frame whose RGB-D estimates all fell back then floats in height, pinned only by
    two nearly parallel along-track constraints whose millimetre disagreement (slip, scale) lands it metres up
    or down. The robot stays on the ground, which the messages do not say but the params model does: its
    height and roll/pitch sigmas (``unobserved_*`` per metre, as in ``wheel_covariance``) are added as
    information, so a message that does observe them (3-D odometry) keeps its own, tighter values.
    """
    d = float(np.linalg.norm(T_bi_bj[:3, 3]))
    angle = float(Rotation.from_matrix(T_bi_bj[:3, :3]).magnitude())
    tilt, vertical = _planar_sigmas(d, angle, noise)
    planar = np.zeros((6, 6))
    planar[0, 0] = planar[1, 1] = 1.0 / tilt**2 if tilt > 0 else 0.0
    planar[5, 5] = 1.0 / vertical**2 if vertical > 0 else 0.0
    sym = 0.5 * (cov + cov.T)
    info = np.linalg.inv(sym) + planar
    fused = np.linalg.inv(info)
    return np.asarray(0.5 * (fused + fused.T), dtype=np.float64)


def covariance_from_twist(
    twist_cov: NDArray[np.float64], seconds: float, sample_period: float
) -> NDArray[np.float64] | None:
    """Relative-pose covariance from the messages' twist covariance, or None where it is not meaningful.

    A twist covariance ``S`` (of white velocity noise at the message period ``h``) integrates over ``dt``
    to a displacement covariance ``S h dt``. Not meaningful: non-finite, all zeros (drivers that leave
    it unset), ROS's -1 "unknown" marker, or not positive semi-definite.
    """
    S = np.asarray(twist_cov, dtype=np.float64)
    if S.shape != (6, 6) or not np.isfinite(S).all() or not np.any(S) or S[0, 0] == ROS_UNKNOWN:
        return None
    S = 0.5 * (S + S.T)
    if np.linalg.eigvalsh(S).min() < -1e-12 * max(1.0, float(np.abs(S).max())):
        return None
    # ROS twist order is (vx, vy, vz, wx, wy, wz); GTSAM's tangent is (rotation, translation)
    order = [3, 4, 5, 0, 1, 2]
    return S[np.ix_(order, order)] * sample_period * max(seconds, sample_period)


def gyro_rotation_sigma(seconds: float, imu: ImuConfig) -> float:
    """Rotation sigma (rad) of a gyro-integrated rotation over ``seconds``: bias drift (linear) plus
    angle random walk (square root), floored."""
    dt = max(float(seconds), 0.0)
    return float(
        np.radians(imu.sigma_floor_deg + imu.bias_deg_per_s * dt + imu.random_walk_deg_per_sqrt_s * np.sqrt(dt))
    )


def mahalanobis(delta: NDArray[np.float64], cov: NDArray[np.float64]) -> float:
    """``sqrt(x^T cov^-1 x)``, with a pseudo-inverse guard for near-singular covariances."""
    try:
        return float(np.sqrt(max(0.0, float(delta @ np.linalg.solve(cov, delta)))))
    except np.linalg.LinAlgError:
        return float(np.sqrt(max(0.0, float(delta @ np.linalg.pinv(cov) @ delta))))


def log_se3(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """Tangent ``[rotation, translation]`` of a (small) relative pose; translation taken as is (first
    order), which is what a gate needs."""
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def _frame_with_x(x: NDArray[np.float64]) -> NDArray[np.float64]:
    x = x / np.linalg.norm(x)
    helper = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    y = np.cross(helper, x)
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)
