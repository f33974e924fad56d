"""A torch ``Dataset`` of sample sequences read from croptrail stores, usable without the rest of croptrail.

Each item is one sample of ``sequences.zarr/<spacing>`` of one split: the N RGB frames (oldest first),
the labels of the last (annotated) frame, and — when a registration store is given — the cached shift
matrices Δ and target depths of its N-1 consecutive pairs for one pose source. Images are resized to
``size`` for the network; Δ stays at the camera resolution it was computed at, because the network
resizes it per feature level (paper Eq. 4, ``models.registration.resize_shift``).

Stores are opened read-only, lazily, once per process: a DataLoader worker (fork or spawn) opens its
own handles on first use instead of inheriting the parent's.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from data_schema.errors import StoreError
from data_schema.registration import read_pairs
from data_schema.spec import UNLABELED
from data_schema.store import Store, open_store


@dataclass(frozen=True)
class SequenceSource:
    """Where the samples come from; plain strings so that the dataset pickles into workers."""

    raw: str
    sequences: str
    registration: str | None = None
    spacing: str = "random"
    split: str = "train"
    pose_source: str = "refined"


class SequenceDataset(Dataset[dict[str, Any]]):
    """Items: ``frames`` float32 [N,3,h,w] in [0,1]; ``label`` int64 [h,w] (255 = ignore); with a
    registration store ``shift`` float32 [N-1,H,W,2] px (NaN invalid) and ``target_depth`` float32
    [N-1,H,W] m (0 invalid); ``sample`` (index in the spacing group) and ``recording`` (name)."""

    def __init__(self, source: SequenceSource, size: tuple[int, int] | None = None):
        self.source = source
        self.size = size  # (width, height) for the network, None = as recorded
        sequences = open_store(source.sequences, "sequences")
        group = sequences.group(source.spacing)
        splits = list(sequences.root.attrs["splits"])
        if source.split not in splits:
            raise StoreError(f"{source.sequences} has no split {source.split!r}; it has {splits}.")
        split = group["split"][:]
        self.indices = np.flatnonzero(split == splits.index(source.split))
        self.frames = group["frames"][:]
        self.recording_of = group["recording"][:]
        self.recordings = list(sequences.root.attrs["recordings"])
        if source.registration is not None:
            self._check_registration(sequences)
        self._pid: int | None = None
        self._raw: Store | None = None
        self._reg: Any = None

    def _check_registration(self, sequences: Store) -> None:
        registration = open_store(self.source.registration, "registration")  # type: ignore[arg-type]
        name = f"{self.source.pose_source}/{self.source.spacing}"
        if name not in registration.groups:
            raise StoreError(
                f"{self.source.registration} has no group {name!r} (it has {sorted(registration.groups)}): "
                f"register the pose source {self.source.pose_source!r} for spacing {self.source.spacing!r}."
            )
        group = registration.groups[name]
        if not np.array_equal(group["frames"][:], self.frames) or not np.array_equal(group["recording"][:], self.recording_of):
            raise StoreError(
                f"{self.source.registration}/{name} was computed for other samples than {self.source.sequences}/"
                f"{self.source.spacing}; re-run `croptrail register` after `croptrail sequences`."
            )

    def __len__(self) -> int:
        return len(self.indices)

    def _open(self) -> None:
        if self._pid != os.getpid():
            self._raw = open_store(self.source.raw, "raw")
            if self.source.registration is not None:
                registration = open_store(self.source.registration, "registration")
                self._reg = registration.groups[f"{self.source.pose_source}/{self.source.spacing}"]
            self._pid = os.getpid()

    def __getitem__(self, item: int) -> dict[str, Any]:
        self._open()
        assert self._raw is not None
        sample = int(self.indices[item])
        name = self.recordings[int(self.recording_of[sample])]
        group = self._raw.group(name)
        frames = self.frames[sample]
        order = np.argsort(frames, kind="stable")
        unique, inverse = np.unique(frames, return_inverse=True)
        rgb = group["rgb"].get_orthogonal_selection((unique,))[inverse]  # one read per distinct frame
        del order
        label = group["label"][int(frames[-1])]
        if self.size is not None and (rgb.shape[2], rgb.shape[1]) != self.size:
            rgb = np.stack([cv2.resize(f, self.size, interpolation=cv2.INTER_AREA) for f in rgb])
            label = cv2.resize(label, self.size, interpolation=cv2.INTER_NEAREST)
        out: dict[str, Any] = {
            "frames": torch.from_numpy(np.ascontiguousarray(rgb.transpose(0, 3, 1, 2))).float().div_(255.0),
            "label": torch.from_numpy(label.astype(np.int64)),
            "sample": sample,
            "recording": name,
        }
        if self._reg is not None:
            shift, depth = read_pairs(self._reg, sample)
            out["shift"] = torch.from_numpy(shift)
            out["target_depth"] = torch.from_numpy(depth)
        return out


def label_counts(source: SequenceSource, num_classes: int) -> np.ndarray:
    """Pixel counts per class over the distinct labelled frames of a split (for the class weights)."""
    dataset = SequenceDataset(source)
    raw = open_store(source.raw, "raw")
    counts = np.zeros(num_classes, dtype=np.int64)
    seen = {(int(dataset.recording_of[s]), int(dataset.frames[s][-1])) for s in dataset.indices}
    for recording, frame in sorted(seen):
        label = raw.group(dataset.recordings[recording])["label"][frame]
        valid = label != UNLABELED
        counts += np.bincount(label[valid].ravel(), minlength=num_classes)[:num_classes]
    return counts


def default_path(path: str | Path) -> str:
    return str(Path(path))
