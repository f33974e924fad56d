"""Test-time controls of the registration an ST model is fed: what is left of its gain when Δ is wrong.

- ``identity``: every valid shift set to 0 (the right validity, no motion): the model fuses unaligned features;
- ``shuffled``: Δ and z_j of another sample (a fixed, seeded derangement): the same statistics, the wrong geometry.
  If shuffled Δ scores like the true Δ, the gain is not alignment.

And :func:`shift_error`: how far one Δ is from another (the ground truth's), in pixels at the size it is given.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import Dataset

Control = Literal["identity", "shuffled"]
CONTROLS: tuple[Control, ...] = ("identity", "shuffled")


def derangement(n: int, seed: int) -> np.ndarray:
    """A seeded permutation of ``range(n)`` that moves every index (n >= 2): each sample gets another's Δ."""
    if n < 2:
        raise ValueError(f"shuffling Δ needs at least 2 samples, got {n}")
    rng = np.random.default_rng(seed)
    while True:
        order = rng.permutation(n)
        if not np.any(order == np.arange(n)):
            return order


class RegistrationControl(Dataset[dict[str, Any]]):
    """``dataset`` (items with ``shift [N-1, H, W, 2]`` and ``target_depth``) with Δ replaced as ``control`` says."""

    def __init__(self, dataset: Dataset[dict[str, Any]], control: Control, seed: int = 0) -> None:
        if control not in CONTROLS:
            raise ValueError(f"unknown registration control {control!r}; choose one of {', '.join(CONTROLS)}")
        self.dataset, self.control = dataset, control
        n = len(dataset)  # type: ignore[arg-type]  # map-style datasets have a length
        self.order = derangement(n, seed) if control == "shuffled" else np.arange(n)

    def __len__(self) -> int:
        return len(self.order)

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = dict(self.dataset[index])
        if "shift" not in item:
            raise ValueError("a registration control needs samples with Δ (an ST model's dataset)")
        if self.control == "identity":
            shift = item["shift"]
            item["shift"] = torch.where(torch.isfinite(shift), torch.zeros_like(shift), shift)
        else:
            other = self.dataset[int(self.order[index])]
            item["shift"], item["target_depth"] = other["shift"], other["target_depth"]
        return item


def lands(shift: torch.Tensor) -> torch.Tensor:
    """Pixels whose Δ is finite and moves them to a cell inside the image: the pixels the forward warp carries (a Δ
    that leaves the image carries nothing, like an invalid one)."""
    h, w = shift.shape[-3], shift.shape[-2]
    x = torch.arange(w, dtype=shift.dtype).view(w, 1) + shift[..., 0:1]
    y = torch.arange(h, dtype=shift.dtype).view(h, 1, 1) + shift[..., 1:2]
    inside = (x >= -0.5) & (x < w - 0.5) & (y >= -0.5) & (y < h - 0.5)  # NaN compares False
    return inside[..., 0]


def shift_error(shifts: Sequence[torch.Tensor], references: Sequence[torch.Tensor]) -> tuple[float, float]:
    """(mean end-point error in pixels over every pixel finite in both, share of the pixels the reference Δ carries
    (:func:`lands`) that this Δ does not) of Δ against reference Δ (e.g. from ground-truth poses)."""
    errors, missing, valid = 0.0, 0, 0
    count = 0
    for shift, reference in zip(shifts, references, strict=True):
        both = torch.isfinite(reference).all(dim=-1) & torch.isfinite(shift).all(dim=-1)
        diff = (shift - reference)[both]
        errors += float(torch.linalg.vector_norm(diff, dim=-1).sum())
        count += int(both.sum())
        carried = lands(reference)
        missing += int((carried & ~lands(shift)).sum())
        valid += int(carried.sum())
    return (errors / count if count else float("nan")), (missing / valid if valid else float("nan"))
