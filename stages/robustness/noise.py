"""Δ computed at test time from noise-injected poses: registration error as a dial, not only as the pose sources
that happen to exist (the paper's Table III question asked as a curve).

Each frame's pose (``T_odom_base`` of a base source, ground truth where the store has it) is perturbed by
independent seeded noise in the base frame: x and y translation ~ N(0, sigma_t) metres and yaw ~ N(0, sigma_yaw)
degrees; Δ of every pair of a sample is then computed from the depth of its first frame (paper Eq. 1-3, as
``croptrail register``) and resized to the network input.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch.utils.data import Dataset

from data_schema.poses import PosesStore
from data_schema.raw import RawStore
from data_schema.sequences import SequencesStore
from data_schema.store import read
from models.registration import compute_shift, relative_camera_motion, resize_shift


def noisy_trajectory(
    trajectory: np.ndarray, sigma_t: float, sigma_yaw_deg: float, rng: np.random.Generator
) -> np.ndarray:
    """``trajectory [F, 4, 4]`` T_odom_base with every pose moved by its own draw (right-multiplied: base frame)."""
    frames = len(trajectory)
    noise = np.tile(np.eye(4), (frames, 1, 1))
    yaw = rng.normal(0.0, sigma_yaw_deg, (frames, 1))
    noise[:, :3, :3] = Rotation.from_euler("z", yaw, degrees=True).as_matrix()
    noise[:, :2, 3] = rng.normal(0.0, sigma_t, (frames, 2))
    return np.asarray(trajectory @ noise)


class NoisyPoseRegistration(Dataset[dict[str, Any]]):
    """``dataset``'s items (network-sized, with the sample index and recording) with Δ and z_j recomputed from the
    base source's poses plus noise. The draws depend on (seed, recording) only: every model sees the same Δ. With
    ``flat`` the depth of each first frame is replaced by one plane facing the camera at its median depth (the
    ``plane`` control: the camera's motion right, the scene's relief gone)."""

    def __init__(
        self,
        dataset: Dataset[dict[str, Any]],
        raw: str,
        sequences: str,
        poses: str,
        spacing: str,
        source: str,
        sigma_t: float,
        sigma_yaw_deg: float,
        seed: int,
        flat: bool = False,
    ) -> None:
        self.dataset, self.flat = dataset, flat
        self.raw = RawStore.open(raw)
        group = SequencesStore.open(sequences).spacing(spacing)
        self.frames = read(group.frames)
        store = PosesStore.open(poses)
        self.trajectories: dict[str, np.ndarray] = {}
        for k, name in enumerate(sorted(r.name for r in self.raw.recordings())):
            if name not in store:
                continue
            clean = np.asarray(read(store.recording(name).trajectory(source)), np.float64)
            rng = np.random.default_rng(np.random.SeedSequence([seed, k]))
            self.trajectories[name] = noisy_trajectory(clean, sigma_t, sigma_yaw_deg, rng)

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]  # map-style datasets have a length

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = dict(self.dataset[index])
        name = str(item["recording"])
        frames = [int(f) for f in self.frames[int(item["sample"])]]
        recording = self.raw.recording(name)
        camera = recording.camera
        trajectory = torch.from_numpy(self.trajectories[name])
        i, j = frames[:-1], frames[1:]
        T = relative_camera_motion(torch.from_numpy(camera.T_base_camera), trajectory[i], trajectory[j])
        depth = torch.from_numpy(np.stack([read(recording.depth, f) for f in i]).astype(np.float32) * 0.001)
        if self.flat:  # a plane facing the camera at the frame's median depth: the right motion, no parallax
            depth = torch.stack([torch.full_like(d, float(d[d > 0].median()) if (d > 0).any() else 0.0) for d in depth])
        shift, target = compute_shift(depth, T.to(torch.float32), torch.from_numpy(camera.K).to(torch.float32))
        height, width = item["label"].shape[-2:]
        item["shift"], item["target_depth"] = resize_shift(shift, target, (int(height), int(width)))
        return item
