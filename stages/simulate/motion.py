"""The robot's motion and what its proprioceptive sensors make of it.

Ground truth is an analytic, smooth trajectory (constant speed along the row plus small sway,
bounce, roll and pitch from sums of sinusoids with seeded phases), so that any stamp can be queried
exactly. Wheel odometry is what a differential-drive robot integrates from its encoders: planar,
with a wheel-radius scale error, slip events (wheels spinning faster than the ground moves) and
white noise. The IMU measures the true body rates and specific force plus bias and noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from data_schema.geometry import compose, invert, make_pose
from stages.simulate.config import CalibrationError, SimulateConfig

GRAVITY = 9.80665

# Amplitudes (m, rad) and frequencies (Hz) of the ground-truth wobble per preset. Soil gives the field
# robot centimetre sway and ~1 degree of roll/pitch; rails keep the glasshouse trolley almost rigid.
_WOBBLE = {
    "field": {
        "sway": (0.03, 0.08),
        "bounce": (0.004, 1.3),
        "roll": (0.012, 0.9),
        "pitch": (0.01, 1.1),
        "yaw": (0.02, 0.08),
    },
    "glasshouse": {
        "sway": (0.002, 0.1),
        "bounce": (0.001, 2.0),
        "roll": (0.002, 1.5),
        "pitch": (0.002, 1.7),
        "yaw": (0.002, 0.1),
    },
}


@dataclass(frozen=True)
class GroundTruth:
    """T_world_base(t) of the robot, t in seconds from the start of the recording."""

    speed: float
    wobble: dict[str, tuple[float, float, float]]  # name -> (amplitude, frequency, phase)

    @classmethod
    def draw(cls, preset: str, speed: float, rng: np.random.Generator) -> GroundTruth:
        wobble = {
            name: (amp * rng.uniform(0.7, 1.3), freq * rng.uniform(0.8, 1.2), rng.uniform(0, 2 * np.pi))
            for name, (amp, freq) in _WOBBLE[preset].items()
        }
        return cls(speed=speed, wobble=wobble)

    def _wave(self, name: str, t: NDArray[np.float64]) -> NDArray[np.float64]:
        amp, freq, phase = self.wobble[name]
        # Two incommensurate harmonics so the motion is not a pure sine.
        return amp * (
            0.8 * np.sin(2 * np.pi * freq * t + phase) + 0.2 * np.sin(2 * np.pi * 2.7 * freq * t + 1.3 * phase)
        )

    def pose(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        t = np.asarray(t, dtype=np.float64)
        position = np.stack([self.speed * t, self._wave("sway", t), self._wave("bounce", t)], axis=-1)
        euler = np.stack([self._wave("roll", t), self._wave("pitch", t), self._wave("yaw", t)], axis=-1)
        return make_pose(Rotation.from_euler("xyz", euler.reshape(-1, 3)).as_matrix().reshape(*t.shape, 3, 3), position)

    def body_twist(self, t: NDArray[np.float64], h: float = 1e-4) -> NDArray[np.float64]:
        """(v, w) in base_link by central differences of the exact pose: what a perfect sensor sees."""
        before, after = self.pose(t - h), self.pose(t + h)
        delta = compose(invert(before), after)
        v = delta[..., :3, 3] / (2 * h)
        w = Rotation.from_matrix(delta[..., :3, :3].reshape(-1, 3, 3)).as_rotvec().reshape(*np.shape(t), 3) / (2 * h)
        return np.concatenate([v, w], axis=-1)

    def world_acceleration(self, t: NDArray[np.float64], h: float = 1e-3) -> NDArray[np.float64]:
        def p(s: NDArray[np.float64]) -> NDArray[np.float64]:
            return self.pose(s)[..., :3, 3]

        return (p(t + h) - 2 * p(t) + p(t - h)) / h**2


@dataclass(frozen=True)
class WheelOdometry:
    """Planar odometry integrated at ``rate`` Hz: stamps (s), T_odom_base, measured body twist, slip flag."""

    t: NDArray[np.float64]
    pose: NDArray[np.float64]
    twist: NDArray[np.float64]
    slipping: NDArray[np.bool_]


def simulate_wheel_odometry(
    gt: GroundTruth, config: SimulateConfig, t_end: float, rng: np.random.Generator
) -> WheelOdometry:
    """Integrate encoder speed and yaw rate the way a differential-drive base controller does."""
    cfg = config.odometry
    dt = 1.0 / cfg.rate_hz
    t = np.arange(0.0, t_end + dt / 2, dt)
    true = gt.body_twist(t)
    slip = _slip_profile(
        t, config.preset_value("slip_rate"), cfg.slip_duration, config.preset_value("slip_magnitude"), rng
    )
    scale = 1.0 + config.preset_value("scale_error") * rng.choice([-1.0, 1.0])
    v = true[:, 0] * scale * (1.0 + slip) * (1.0 + cfg.speed_noise * rng.standard_normal(len(t)))
    w = true[:, 5] + cfg.yaw_rate_noise * rng.standard_normal(len(t))
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * dt)])
    step = 0.5 * (v[1:] + v[:-1]) * dt
    mid_yaw = 0.5 * (yaw[1:] + yaw[:-1])
    xy = np.vstack([[0.0, 0.0], np.cumsum(np.column_stack([step * np.cos(mid_yaw), step * np.sin(mid_yaw)]), axis=0)])
    # REP-105: the odom frame is where the robot was at power-up, so odometry starts at the identity.
    pose = make_pose(Rotation.from_euler("z", yaw[:, None]).as_matrix(), np.column_stack([xy, np.zeros(len(t))]))
    twist = np.zeros((len(t), 6))
    twist[:, 0], twist[:, 5] = v, w
    return WheelOdometry(t=t, pose=pose, twist=twist, slipping=slip > 0)


def _slip_profile(
    t: NDArray[np.float64], rate: float, mean_duration: float, magnitude: float, rng: np.random.Generator
) -> NDArray[np.float64]:
    """Relative extra wheel speed: a Poisson train of slip events with exponential lengths."""
    slip = np.zeros(len(t))
    if rate <= 0 or magnitude <= 0 or len(t) == 0:
        return slip
    n_events = rng.poisson(rate * (t[-1] - t[0]))
    for start in rng.uniform(t[0], t[-1], n_events):
        length = rng.exponential(mean_duration)
        strength = magnitude * rng.uniform(0.5, 1.5)
        inside = (t >= start) & (t < start + length)
        # Smooth onset and release, as traction is lost and regained over a few tens of ms.
        phase = np.clip((t[inside] - start) / max(length, 1e-3), 0, 1)
        slip[inside] = np.maximum(slip[inside], strength * np.sin(np.pi * phase) ** 0.5)
    return slip


@dataclass(frozen=True)
class ImuSamples:
    t: NDArray[np.float64]
    angular_velocity: NDArray[np.float64]
    linear_acceleration: NDArray[np.float64]


def simulate_imu(gt: GroundTruth, config: SimulateConfig, t_end: float, rng: np.random.Generator) -> ImuSamples:
    """Gyro = body rate + bias + noise; accelerometer = specific force R^T (a - g) + bias + noise."""
    cfg = config.imu
    t = np.arange(0.0, t_end, 1.0 / cfg.rate_hz)
    twist = gt.body_twist(t)
    R_world_base = gt.pose(t)[:, :3, :3]
    specific_force_world = gt.world_acceleration(t) + np.array([0.0, 0.0, GRAVITY])
    accel = np.einsum("nji,nj->ni", R_world_base, specific_force_world)
    gyro_bias = cfg.gyro_bias * rng.standard_normal(3)
    accel_bias = cfg.accel_bias * rng.standard_normal(3)
    gyro = twist[:, 3:] + gyro_bias + cfg.gyro_noise * rng.standard_normal((len(t), 3))
    accel = accel + accel_bias + cfg.accel_noise * rng.standard_normal((len(t), 3))
    return ImuSamples(t=t, angular_velocity=gyro, linear_acceleration=accel)


def camera_stamps(config: SimulateConfig, t_end: float, rng: np.random.Generator) -> NDArray[np.float64]:
    """Frame times at ``fps`` with Gaussian jitter and random drops; strictly increasing."""
    period = 1.0 / config.fps
    nominal = np.arange(0.0, t_end - 1e-9, period)
    jitter = np.clip(config.stamp_jitter_ms * 1e-3 * rng.standard_normal(len(nominal)), -0.3 * period, 0.3 * period)
    keep = rng.random(len(nominal)) >= config.drop_probability
    keep[0] = True
    stamps = np.clip(nominal + jitter, 0.0, t_end)[keep]
    return np.maximum.accumulate(stamps)


def camera_extrinsics(preset: str, mount_height: float) -> dict[str, NDArray[np.float64]]:
    """The /tf_static chain: base_link -> camera_link (REP-103 body axes) -> camera_color_optical_frame."""
    link_to_optical = Rotation.from_matrix(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
    if preset == "field":  # nadir: camera_link x (the lens axis) points down
        base_to_link = make_pose(Rotation.from_euler("y", 90, degrees=True).as_matrix(), [0.35, 0.0, mount_height])
    else:  # side-looking at the plants on the robot's left
        base_to_link = make_pose(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0.0, 0.1, mount_height])
    # The colour optical centre sits 15 mm beside camera_link's origin, like a D435i's colour imager.
    link_to_optical_pose = make_pose(link_to_optical.as_matrix(), [0.0, 0.015, 0.0])
    imu = make_pose(np.eye(3), [0.0, 0.0, 0.2])
    return {
        "T_base_link_camera_link": base_to_link,
        "T_camera_link_optical": link_to_optical_pose,
        "T_base_camera": compose(base_to_link, link_to_optical_pose),
        "T_base_imu": imu,
    }


def intrinsics(width: int, height: int, horizontal_fov_deg: float) -> NDArray[np.float64]:
    """Pinhole K with square pixels and the principal point at the image centre (pixel centres at integers)."""
    fx = (width / 2) / np.tan(np.radians(horizontal_fov_deg) / 2)
    return np.array([[fx, 0.0, (width - 1) / 2], [0.0, fx, (height - 1) / 2], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Calibration:
    """True and published camera calibration of one recording.

    The renderer uses ``K`` and ``tf`` (the true ones); the bag's CameraInfo and /tf_static carry
    ``K_published`` and ``tf_published``, off by exactly the magnitudes of the config's
    :class:`~stages.simulate.config.CalibrationError`, in seeded random directions.
    """

    K: NDArray[np.float64]
    tf: dict[str, NDArray[np.float64]]
    K_published: NDArray[np.float64]
    tf_published: dict[str, NDArray[np.float64]]


def perturbed_calibration(
    K: NDArray[np.float64],
    tf: dict[str, NDArray[np.float64]],
    cfg: CalibrationError,
    width: int,
    rng: np.random.Generator,
) -> Calibration:
    """The calibration a user would publish: the mount error is a rotation of ``mount_rotation_deg``
    about a random axis and a shift of ``mount_translation_m`` in a random direction, both in the
    optical frame (``T_base_camera_published = T_base_camera @ error``), carried by the
    base_link -> camera_link transform; fx and fy share a relative error of ``focal_error`` with a
    random sign; the principal point moves ``principal_point_error * width`` pixels in a random
    direction. Always draws 3 + 3 normals and 2 uniforms, in that order."""
    axis, direction = rng.standard_normal(3), rng.standard_normal(3)
    sign_draw, angle = rng.random(2)
    axis /= max(float(np.linalg.norm(axis)), 1e-12)
    direction /= max(float(np.linalg.norm(direction)), 1e-12)
    error = make_pose(
        Rotation.from_rotvec(axis * np.radians(cfg.mount_rotation_deg)).as_matrix(), direction * cfg.mount_translation_m
    )
    T_base_camera = compose(tf["T_base_camera"], error)
    published = dict(tf)
    published["T_base_camera"] = T_base_camera
    published["T_base_link_camera_link"] = compose(T_base_camera, invert(tf["T_camera_link_optical"]))
    K_pub = np.array(K, dtype=np.float64, copy=True)
    sign = 1.0 if sign_draw < 0.5 else -1.0
    K_pub[0, 0] *= 1.0 + sign * cfg.focal_error
    K_pub[1, 1] *= 1.0 + sign * cfg.focal_error
    shift = cfg.principal_point_error * width
    K_pub[0, 2] += shift * np.cos(2 * np.pi * angle)
    K_pub[1, 2] += shift * np.sin(2 * np.pi * angle)
    return Calibration(K=np.asarray(K, np.float64), tf=tf, K_published=K_pub, tf_published=published)
