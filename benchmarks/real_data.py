"""The real RGB-D sequences of ``../shared/data/real`` as arrays, and wheel-like priors made from their reference poses.

Used by ``bench_refine_real.py`` (and by tests, which skip when the folder is absent). Nothing here is
part of croptrail itself: a user's own recordings arrive through ``croptrail extract``.

A handheld camera has no wheels, so a wheel-like prior is made from the reference poses at documented
noise levels, per native frame (30 Hz) and then subsampled with the frames, so that a subsampled prior
accumulates the error of the frames it skips as real odometry would:

- ``smooth``: translation over-counted by 5 % (wheel-radius error), a slip burst over a quarter of the
  sequence where it is over-counted by a further 40 %, and rotations scaled by 1.02 (a yaw-rate
  miscalibration);
- ``rough``: ``smooth`` plus white noise per native frame: 0.4 deg of yaw (rotation about the base's up
  axis) and 1.5 mm of translation;
- ``bad`` (wide-baseline pairs only): 10 % scale error, 3 deg of yaw and 3 cm of translation error on the
  pair's motion.

The base frame is REP-103 (x forward = the optical axis, z up = -y optical), ``T_base_camera`` the fixed
rotation between the two.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from data_schema.geometry import interpolate_poses, invert, make_pose, nearest_rigid, read_tum

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
#: Optical (x right, y down, z forward) -> REP-103 base (x forward, y left, z up).
T_BASE_CAMERA = make_pose(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), np.zeros(3))


@dataclass
class RealSequence:
    name: str
    rgb: NDArray[np.uint8]  # [n, h, w, 3]
    depth_mm: NDArray[np.uint16]  # [n, h, w]
    K: NDArray[np.float64]
    stamp_ns: NDArray[np.int64]
    T_world_camera: NDArray[np.float64]

    @property
    def base_poses(self) -> NDArray[np.float64]:
        """Reference ``T_odom_base`` (the camera's reference pose, REP-103 axes)."""
        return self.T_world_camera @ invert(T_BASE_CAMERA)

    def every(self, k: int) -> RealSequence:
        s = slice(None, None, k)
        return RealSequence(
            f"{self.name}_every{k}", self.rgb[s], self.depth_mm[s], self.K, self.stamp_ns[s], self.T_world_camera[s]
        )


def available() -> bool:
    return (REAL / "tum_fr1_rpy" / "associations.txt").exists() and (REAL / "7scenes_redkitchen" / "data").exists()


def load_tum_fr1_rpy() -> RealSequence:
    root = REAL / "tum_fr1_rpy"
    rows = [line.split() for line in (root / "associations.txt").read_text().splitlines() if line.strip()]
    rgb = np.stack([cv2.cvtColor(cv2.imread(str(root / r[1]), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for r in rows])
    # TUM depth: 5000 per metre -> millimetres
    depth = np.stack(
        [
            (cv2.imread(str(root / r[3]), cv2.IMREAD_UNCHANGED).astype(np.float64) / 5.0).round().astype(np.uint16)
            for r in rows
        ]
    )
    stamps = np.array([int(round(float(r[0]) * 1e9)) for r in rows], dtype=np.int64)
    gt_t, gt = read_tum(root / "groundtruth.txt")
    poses, _ = interpolate_poses(gt_t, gt, stamps, outside="clamp")
    K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    return RealSequence("tum_fr1_rpy", rgb, depth, K, stamps, poses)


def load_7scenes_redkitchen() -> RealSequence:
    """The 120 frames minus those repeated byte for byte from the previous one (a stalled sensor frame,
    which a real pipeline drops: its KinectFusion pose moved on while the image did not)."""
    root = REAL / "7scenes_redkitchen"
    dup_file = root / "duplicates.txt"
    duplicates = (
        {int(line) for line in dup_file.read_text().split("\n") if line.strip().isdigit()}
        if dup_file.exists()
        else set()
    )
    files = sorted((root / "data").glob("frame-*.color.jpg"))
    index = [int(f.name.split("-")[1].split(".")[0]) for f in files]
    keep = [(i, f) for i, f in zip(index, files, strict=True) if i not in duplicates]
    rgb = np.stack([cv2.cvtColor(cv2.imread(str(f), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for _, f in keep])
    depth = np.stack([cv2.imread(str(f).replace(".color.jpg", ".depth.png"), cv2.IMREAD_UNCHANGED) for _, f in keep])
    depth = np.where(depth >= 65535, 0, depth).astype(np.uint16)  # 65535: no reading in 7-Scenes
    # KinectFusion's printed 4x4s are ~3e-4 off orthonormal: project them onto SE(3)
    poses, _ = nearest_rigid(np.stack([np.loadtxt(str(f).replace(".color.jpg", ".pose.txt")) for _, f in keep]))
    stamps = np.array([int(round(i / 30.0 * 1e9)) for i, _ in keep], dtype=np.int64)
    K = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
    return RealSequence("7scenes_redkitchen", rgb, depth, K, stamps, poses)


def make_prior(reference: NDArray[np.float64], kind: str, seed: int = 0) -> NDArray[np.float64]:
    """A wheel-like ``T_odom_base`` trajectory from reference base poses (see the module docstring)."""
    rng = np.random.default_rng(seed)
    n = len(reference)
    out = [reference[0].copy()]
    burst = (n // 2, n // 2 + max(1, n // 4))
    for k in range(1, n):
        step = invert(reference[k - 1]) @ reference[k]
        scale = 1.05 * (1.4 if burst[0] <= k < burst[1] else 1.0)
        rot = Rotation.from_matrix(step[:3, :3]).as_rotvec() * 1.02
        t = step[:3, 3] * scale
        if kind == "rough":
            rot = (
                Rotation.from_rotvec([0, 0, np.radians(0.4) * rng.standard_normal()]) * Rotation.from_rotvec(rot)
            ).as_rotvec()
            t = t + 0.0015 * rng.standard_normal(3)
        elif kind != "smooth":
            raise ValueError(f"unknown prior kind {kind!r}")
        out.append(out[-1] @ make_pose(Rotation.from_rotvec(rot).as_matrix(), t))
    return np.stack(out)


def bad_pair_prior(T_bi_bj: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.float64]:
    """The pair's base motion with 10 % scale error, 3 deg yaw and 3 cm translation error (random directions)."""
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    yaw = np.radians(3.0) * rng.choice([-1.0, 1.0])
    R = Rotation.from_rotvec([0, 0, yaw]).as_matrix() @ T_bi_bj[:3, :3]
    return make_pose(R, T_bi_bj[:3, 3] * 1.1 + 0.03 * direction)


def write_raw(
    path: Path, sequence: RealSequence, wheel: NDArray[np.float64], *, gt: NDArray[np.float64] | None = None
) -> Path:
    """A raw store with one recording: the real frames, ``wheel`` as its wheel odometry, ``gt`` as ground truth."""
    from data_schema.store import create_store

    n, h, w = sequence.depth_mm.shape
    with create_store(path, "raw", provenance={"inputs": [str(REAL / sequence.name)], "config": {}}) as writer:
        attrs = {
            "K": sequence.K,
            "distortion": np.zeros(5),
            "image_size": [w, h],
            "T_base_camera": T_BASE_CAMERA,
            "class_names": ["background", "object"],
            "frame_ids": {"camera": "camera"},
            "topics": {},
        }
        group = writer.group(sequence.name, attrs=attrs)
        writer.write_array(group, "stamp_ns", sequence.stamp_ns)
        writer.write_array(group, "rgb", sequence.rgb)
        writer.write_array(group, "depth", sequence.depth_mm)
        writer.write_array(group, "label", np.full((n, h, w), 255, np.uint8))
        writer.write_array(group, "labeled", np.zeros(n, bool))
        writer.write_array(group, "wheel_pose", wheel)
        writer.write_array(group, "wheel/stamp_ns", sequence.stamp_ns)
        writer.write_array(group, "wheel/pose", wheel)
        if gt is not None:
            writer.write_array(group, "gt_pose", gt)
    return path
