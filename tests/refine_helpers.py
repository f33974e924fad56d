"""Test data for croptrail refine: noise-free RGB-D frames of an analytic crop-row scene rendered at known
poses (Open3D ray casting), and raw stores written from any frames through ``data_schema.create_store``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from data_schema import create_store
from data_schema.geometry import compose, invert, make_pose

WIDTH, HEIGHT = 160, 128
K = np.array([[150.0, 0.0, (WIDTH - 1) / 2], [0.0, 150.0, (HEIGHT - 1) / 2], [0.0, 0.0, 1.0]])
#: Nadir camera 0.6 m above the ground, 0.35 m ahead of base_link (optical z down, x right of travel).
T_BASE_CAMERA = make_pose(np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]), [0.35, 0.0, 0.6])
PERIOD_NS = 66_666_667
T0_NS = 1_700_000_000_000_000_000


def base_trajectory(n: int, step: float = 0.02, yaw_deg: float = 0.4) -> NDArray[np.float64]:
    """T_world_base of a robot driving along x at ``step`` per frame, turning slowly, with a little bounce."""
    poses = []
    for k in range(n):
        R = Rotation.from_euler("zyx", [yaw_deg * k, 0.15 * np.sin(k), 0.1 * np.cos(1.3 * k)], degrees=True)
        poses.append(make_pose(R.as_matrix(), [step * k, 0.0005 * k * k, 0.002 * np.sin(0.7 * k)]))
    return np.stack(poses)


class Scene:
    """Ground with plant-like bumps and a smooth procedural texture: exact depth and colour by ray casting."""

    def __init__(self, seed: int = 0):
        import open3d as o3d

        rng = np.random.default_rng(seed)
        xs = np.arange(-0.6, 1.6, 0.01)
        ys = np.arange(-0.7, 0.7, 0.01)
        X, Y = np.meshgrid(xs, ys)
        Z = 0.01 * np.sin(X * 3.0) * np.cos(Y * 2.0)
        for _ in range(70):
            cx, cy = rng.uniform(-0.6, 1.6), rng.uniform(-0.7, 0.7)
            r, h = rng.uniform(0.03, 0.07), rng.uniform(0.03, 0.08)
            Z += h * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * r * r))
        vertices = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1).astype(np.float32)
        ny, nx = X.shape
        idx = np.arange(nx * ny).reshape(ny, nx)
        a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        triangles = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.uint32)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
        self.phase = rng.uniform(0, 2 * np.pi, 6)

    def colour(self, p: NDArray[np.float64]) -> NDArray[np.float64]:
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        f = self.phase
        g = 0.45 + 0.18 * np.sin(x / 0.021 + f[0]) * np.sin(y / 0.017 + f[1]) + 0.12 * np.sin((x + y) / 0.047 + f[2])
        g = g + 1.5 * z
        return np.stack([g + 0.05 * np.sin(x / 0.03 + f[3]), g + 0.1 * np.sin(y / 0.025 + f[4]), 0.8 * g], axis=-1)

    def render(self, T_world_camera: NDArray[np.float64]) -> tuple[NDArray[np.uint8], NDArray[np.uint16]]:
        import open3d as o3d

        v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
        dirs_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=float)], axis=-1)
        R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
        dirs = dirs_cam @ R.T
        rays = np.concatenate([np.broadcast_to(t, dirs.shape), dirs], axis=-1).astype(np.float32)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        depth = np.where(np.isfinite(hit), hit, 0.0)  # the ray's z component is 1: t_hit is the depth
        points = t + dirs * depth[..., None]
        rgb = np.clip(self.colour(points) * 255, 0, 255).astype(np.uint8)
        rgb[depth == 0] = 0
        return rgb, np.round(depth * 1000).astype(np.uint16)


def render_recording(scene: Scene, gt: NDArray[np.float64]) -> tuple[NDArray[np.uint8], NDArray[np.uint16]]:
    frames = [scene.render(compose(T, T_BASE_CAMERA)) for T in gt]
    return np.stack([f[0] for f in frames]), np.stack([f[1] for f in frames])


def write_raw_store(
    path: Path,
    rgb: NDArray[np.uint8],
    depth: NDArray[np.uint16],
    wheel: NDArray[np.float64],
    gt: NDArray[np.float64] | None = None,
    *,
    K_matrix: NDArray[np.float64] = K,
    T_base_camera: NDArray[np.float64] = T_BASE_CAMERA,
    imu: tuple[NDArray[np.int64], NDArray[np.float64]] | None = None,
    name: str = "rec0",
) -> Path:
    """A valid raw store with one recording of the given frames and poses (wheel relative to its first pose)."""
    n, h, w = depth.shape
    stamps = T0_NS + np.arange(n, dtype=np.int64) * PERIOD_NS
    with create_store(path, "raw", provenance={"inputs": ["synthetic"], "config": {}}) as writer:
        attrs = {
            "K": K_matrix,
            "distortion": np.zeros(5),
            "image_size": [w, h],
            "T_base_camera": T_base_camera,
            "class_names": ["soil", "crop"],
            "frame_ids": {"camera": "camera"},
            "topics": {},
        }
        if imu is not None:
            attrs["T_base_imu"] = np.eye(4)
        group = writer.group(name, attrs=attrs)
        writer.write_array(group, "stamp_ns", stamps)
        writer.write_array(group, "rgb", rgb)
        writer.write_array(group, "depth", depth)
        writer.write_array(group, "label", np.full((n, h, w), 255, np.uint8))
        writer.write_array(group, "labeled", np.zeros(n, bool))
        writer.write_array(group, "wheel_pose", wheel)
        writer.write_array(group, "wheel/stamp_ns", stamps)
        writer.write_array(group, "wheel/pose", wheel)
        if gt is not None:
            writer.write_array(group, "gt_pose", gt)
        if imu is not None:
            writer.write_array(group, "imu/stamp_ns", imu[0])
            writer.write_array(group, "imu/angular_velocity", imu[1])
    return path


def slipping_wheel(gt: NDArray[np.float64], scale: float = 1.1) -> NDArray[np.float64]:
    """Wheel odometry that over-counts the travelled distance by ``scale`` (slip) and misses the bounce."""
    wheel = [gt[0]]
    for k in range(1, len(gt)):
        step = invert(gt[k - 1]) @ gt[k]
        yaw = Rotation.from_matrix(step[:3, :3]).as_euler("zyx")[0]
        planar = make_pose(Rotation.from_euler("z", yaw).as_matrix(), [scale * step[0, 3], scale * step[1, 3], 0.0])
        wheel.append(wheel[-1] @ planar)
    return np.stack(wheel)


def camera_motion_errors(
    trajectory: NDArray[np.float64], gt: NDArray[np.float64], gap: int = 1
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(translation m, rotation deg) errors of the Eq. 1 camera motion over ``gap`` frames."""
    from stages.refine.metrics import rpe

    return rpe(trajectory, gt, T_BASE_CAMERA, gap)


def gyro_samples(
    gt: NDArray[np.float64], rate_hz: float = 200.0, bias: float = 0.0
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Body-rate samples (rad/s, base frame) consistent with the ground-truth orientation, plus a bias."""
    n = len(gt)
    t_frames = np.arange(n) * PERIOD_NS * 1e-9
    from scipy.spatial.transform import Slerp

    slerp = Slerp(t_frames, Rotation.from_matrix(gt[:, :3, :3]))
    t = np.arange(0.0, t_frames[-1], 1.0 / rate_hz)
    t = np.append(t, t_frames[-1])
    R = slerp(t)
    dt = np.diff(t)
    rates = (R[:-1].inv() * R[1:]).as_rotvec() / dt[:, None]
    mid = np.concatenate([rates[:1], 0.5 * (rates[1:] + rates[:-1]), rates[-1:]])
    return T0_NS + np.round(t * 1e9).astype(np.int64), mid + bias
