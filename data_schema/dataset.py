"""A torch ``Dataset`` of sample sequences read from croptrail stores, usable without the rest of croptrail.

Each item is one sample of ``sequences.zarr/<spacing>`` of one split: the N RGB frames (oldest first),
the labels of the last (annotated) frame, and — when a registration store is given — the cached shift
matrices Δ and target depths of its N-1 consecutive pairs for one pose source. Images are resized to
``size`` for the network; Δ stays at the camera resolution it was computed at. Resizing Δ is not a
plain image resize (invalid pixels must stay out, shifts scale with the size: paper Eq. 4), so it is
left to ``models.registration.resize_shift`` — croptrail's recurrent models take Δ at their input
size, and ``stages.train`` resizes it in a ``transform`` (in the workers).

Stores are opened read-only, lazily, once per process: a DataLoader worker (fork or spawn) opens its
own handles on first use instead of inheriting the parent's.

Resizing uses torch only (no OpenCV), so the module needs nothing but torch, numpy and zarr: RGB by
area averaging (``F.interpolate(mode="area")``, OpenCV's INTER_AREA for integer factors) or bicubic
(``rgb_resize="bicubic"``: the paper's BUP20 input), labels by nearest pixel centre. ``last_only=True``
reads only the labelled last frame (still-image models), and ``transform`` (a picklable callable, item ->
item) runs in the worker, e.g. to resize Δ to the network size where the models layer is available.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch.utils.data import Dataset

from data_schema.errors import StoreError
from data_schema.raw import RawStore
from data_schema.registration import RegistrationGroup, RegistrationStore, check_matches
from data_schema.sequences import SequencesStore
from data_schema.spec import UNLABELED
from data_schema.store import ZArray, read, read_many

#: How RGB frames are resized to the network input (labels: always nearest).
RgbResize = Literal["area", "bicubic"]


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
    """Items: ``frames`` float32 [N,3,h,w] in [0,1] ([1,3,h,w] with ``last_only``); ``label`` int64 [h,w]
    (255 = ignore); with a registration store ``shift`` float32 [N-1,H,W,2] px (NaN invalid) and
    ``target_depth`` float32 [N-1,H,W] m (0 invalid); ``sample`` (index in the spacing group) and
    ``recording`` (name). ``transform(item) -> item`` is applied last, in the worker."""

    def __init__(
        self,
        source: SequenceSource,
        size: tuple[int, int] | None = None,
        *,
        last_only: bool = False,
        transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        rgb_resize: RgbResize = "area",
    ):
        self.source = source
        self.rgb_resize: RgbResize = rgb_resize
        self.size = None if size is None else (int(size[0]), int(size[1]))  # (width, height), None = as recorded
        self.last_only = last_only
        self.transform = transform
        sequences = SequencesStore.open(source.sequences)
        group = sequences.spacing(source.spacing)
        split_code = sequences.split_index(source.split)
        self.indices = np.flatnonzero(read(group.split) == split_code)
        self.frames = read(group.frames)
        self.recording_of = read(group.recording)
        self.recordings = sequences.recordings
        if source.registration is not None:
            check_matches(RegistrationStore.open(source.registration), sequences, source.pose_source, source.spacing)
        self._pid: int | None = None
        self._raw: RawStore | None = None
        self._reg: RegistrationGroup | None = None

    def __len__(self) -> int:
        return len(self.indices)

    def _open(self) -> None:
        if self._pid != os.getpid():
            self._raw = RawStore.open(self.source.raw)
            if self.source.registration is not None:
                registration = RegistrationStore.open(self.source.registration)
                self._reg = registration.group(self.source.pose_source, self.source.spacing)
            self._pid = os.getpid()

    def __getitem__(self, item: int) -> dict[str, Any]:
        self._open()
        assert self._raw is not None
        sample = int(self.indices[item])
        name = self.recordings[int(self.recording_of[sample])]
        recording = self._raw.recording(name)
        frames = self.frames[sample][-1:] if self.last_only else self.frames[sample]
        unique, inverse = np.unique(frames, return_inverse=True)
        *runs, label = read_many([*frame_runs(recording.rgb, unique), (recording.label, int(frames[-1]))])
        rgb = np.concatenate(runs, axis=0)[inverse]  # one read per distinct frame, all at once
        images = torch.from_numpy(np.ascontiguousarray(rgb.transpose(0, 3, 1, 2))).float().div_(255.0)
        if self.size is not None and (rgb.shape[2], rgb.shape[1]) != self.size:
            images = resize_rgb(images, self.size, self.rgb_resize)
            label = resize_nearest(label, self.size)
        out: dict[str, Any] = {
            "frames": images,
            "label": torch.from_numpy(label.astype(np.int64)),
            "sample": sample,
            "recording": name,
        }
        if self._reg is not None:
            shift, depth = self._reg.read_pairs(sample)
            out["shift"] = torch.from_numpy(shift)
            out["target_depth"] = torch.from_numpy(depth)
        return out if self.transform is None else self.transform(out)


def resize_rgb(images: torch.Tensor, size: tuple[int, int], mode: RgbResize = "area") -> torch.Tensor:
    """``[N, 3, H, W]`` in [0, 1] -> ``[N, 3, h, w]`` at ``size = (w, h)``: area averaging, or bicubic (clamped to
    [0, 1]: its overshoot at edges is no colour) as the paper resizes BUP20."""
    width, height = size
    if mode == "bicubic":
        return F.interpolate(images, size=(height, width), mode="bicubic", align_corners=False).clamp_(0.0, 1.0)
    return F.interpolate(images, size=(height, width), mode="area")


def read_frames(array: ZArray, frames: NDArray[np.integer[Any]]) -> NDArray[Any]:
    """``array[frames]`` for sorted distinct frame indices, one slice per run of consecutive frames.

    zarr 3.1's ``get_orthogonal_selection`` with an index array is ~25x slower per frame than plain slicing
    on sharded arrays (measured: 66 ms vs 2.4 ms per 640x480 RGB frame), so runs are read as slices.
    """
    return np.concatenate(read_many(frame_runs(array, frames)), axis=0)


def frame_runs(array: ZArray, frames: NDArray[np.integer[Any]]) -> list[tuple[ZArray, slice]]:
    """(array, slice) per run of consecutive frames of sorted distinct indices (see :func:`read_frames`)."""
    frames = np.asarray(frames, dtype=np.int64)
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    return [(array, slice(int(run[0]), int(run[-1]) + 1)) for run in np.split(frames, breaks) if len(run)]


def resize_nearest(image: NDArray[Any], size: tuple[int, int]) -> NDArray[Any]:
    """``image [H, W, ...]`` resampled to ``size = (width, height)`` by the nearest source pixel centre."""
    width, height = size
    rows = np.minimum(((np.arange(height) + 0.5) * image.shape[0] / height).astype(np.int64), image.shape[0] - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * image.shape[1] / width).astype(np.int64), image.shape[1] - 1)
    resized: NDArray[Any] = image[rows[:, None], cols[None, :]]
    return resized


def label_counts(source: SequenceSource, num_classes: int) -> NDArray[np.int64]:
    """Pixel counts per class over the distinct labelled frames of a split (for the class weights).

    Counted at the recorded resolution. A label that is neither a class id ``0..num_classes-1`` nor
    ``UNLABELED`` raises a :class:`StoreError` naming the recording and frame.
    """
    dataset = SequenceDataset(source)
    raw = RawStore.open(source.raw)
    counts = np.zeros(num_classes, dtype=np.int64)
    seen = {(int(dataset.recording_of[s]), int(dataset.frames[s][-1])) for s in dataset.indices}
    for recording, frame in sorted(seen):
        name = dataset.recordings[recording]
        label = read(raw.recording(name).label, frame)
        values = label[label != UNLABELED].ravel()
        found = np.bincount(values, minlength=num_classes)
        if len(found) > num_classes:
            bad = [int(v) for v in np.flatnonzero(found[num_classes:]) + num_classes][:10]
            raise StoreError(
                f"{source.raw}: recording {name!r}, frame {frame} holds label ids {bad} outside the {num_classes} "
                f"classes (0..{num_classes - 1}, {UNLABELED} = not annotated): the labels and the class list "
                "(raw.zarr attrs class_names) disagree. Fix the class list at extract, or the labels."
            )
        counts += found
    return counts
