"""What a trained model is fed, and the checks that its inputs fit it.

A network takes frames at its input size (model.json ``size``, width x height); Δ comes from the registration store
at the camera resolution and is resized here (paper Eq. 4, invalid pixels kept out) by :class:`ToNetworkSize`, in the
DataLoader workers. :func:`network_dataset` builds the dataset a model of a given kind reads (still-image models
read the last frame only, only ST models read Δ), the same for training, evaluation and the study.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from typing import Any, Protocol

from torch.utils.data import Dataset

from data_schema.dataset import RgbResize, SequenceDataset, SequenceSource
from models.registration import resize_shift
from models.trained.errors import TrainedModelError
from models.trained.identity import is_still


class ToNetworkSize:
    """Dataset transform: Δ and z_j resized to the network input (paper Eq. 4, invalid pixels kept out).

    The RGB frames and labels are resized by the dataset; Δ comes at the camera resolution it was cached at.
    Picklable, so it runs in DataLoader workers.
    """

    def __init__(self, size: Sequence[int]):
        self.size = (int(size[0]), int(size[1]))

    def __call__(self, item: dict[str, Any]) -> dict[str, Any]:
        if "shift" in item:
            width, height = self.size
            shift, depth = resize_shift(item["shift"], item["target_depth"], (height, width))
            item["shift"], item["target_depth"] = shift.contiguous(), depth.contiguous()
        return item


class MapDataset(Protocol):
    """A map-style dataset of dict items with a length (torch's ``Dataset`` declares no ``__len__``)."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> dict[str, Any]: ...


class CachedDataset(Dataset[dict[str, Any]]):
    """Keeps each item after its first read (per process: every DataLoader worker holds its own copy)."""

    def __init__(self, dataset: MapDataset):
        self.dataset = dataset
        self._items: dict[int, dict[str, Any]] = {}

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if index not in self._items:
            self._items[index] = self.dataset[index]
        return self._items[index]


def network_dataset(
    source: SequenceSource, model: str, size: Sequence[int], rgb_resize: RgbResize = "area"
) -> SequenceDataset:
    """The samples of ``source`` as ``model`` takes them at input ``size`` (width, height): resized frames, the last
    frame only for still-image models, Δ resized to the input (only when ``source`` names a registration store)."""
    width, height = int(size[0]), int(size[1])
    return SequenceDataset(
        source,
        (width, height),
        last_only=is_still(model),
        transform=ToNetworkSize((width, height)),
        rgb_resize=rgb_resize,
    )


def rgb_resize_of(meta: dict[str, Any]) -> RgbResize:
    """How a trained model's frames were resized (model.json ``rgb_resize``; area before it was recorded)."""
    return "bicubic" if meta.get("rgb_resize") == "bicubic" else "area"


def check_classes(
    folder: str | os.PathLike[str], meta: dict[str, Any], class_lists: Iterable[Sequence[str]], source: str
) -> None:
    """The model predicts the class list of the data it is given (one of ``class_lists``, e.g. per recording)."""
    names = {tuple(names) for names in class_lists}
    if tuple(meta["classes"]) not in names:
        raise TrainedModelError(
            f"{folder} predicts classes {meta['classes']}, but {source} labels {sorted(names)}: it was trained on "
            "another data set."
        )
