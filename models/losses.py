"""Class-weighted cross-entropy (Smitt et al. 2022, Eq. 9; Milioto et al. 2020).

``w_c = 1 / ln(ε + f_c)`` with ``f_c = a_c / Σ a`` the share of class c among the annotated training pixels
and ``ε = 1.02``: rare classes weigh more (at most ``1/ln 1.02 ≈ 50.5``). Pixels labelled ``ignore_index``
(255, not annotated) count nowhere. The authors hard-code the weights with ``f_bg`` taken as 1.0 (bg 1.4223);
here they come from the real training-label frequencies, and the loss keeps them (and the frequencies) as
buffers, so they are saved with the model.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
import torch.nn.functional as F
from torch import nn

from models.errors import ModelError

EPSILON = 1.02
IGNORE_INDEX = 255


def label_counts(
    labels: torch.Tensor | Iterable[torch.Tensor], num_classes: int, ignore_index: int = IGNORE_INDEX
) -> torch.Tensor:
    """Pixels per class ``[K]`` (int64) over one label tensor or an iterable of them; ``ignore_index`` is skipped.

    Raises :class:`ModelError` naming the offending ids when a label is neither a class id nor ``ignore_index``.
    """
    batches = [labels] if isinstance(labels, torch.Tensor) else labels
    counts = torch.zeros(num_classes, dtype=torch.int64)
    for batch in batches:
        flat = torch.as_tensor(batch).reshape(-1).to(torch.int64)
        flat = flat[flat != ignore_index]
        check_label_range(flat, num_classes, ignore_index)
        counts += torch.bincount(flat, minlength=num_classes).cpu()
    return counts


def check_label_range(labels: torch.Tensor, num_classes: int, ignore_index: int = IGNORE_INDEX) -> None:
    """Raise :class:`ModelError` if ``labels`` (ignore_index already removed or kept) hold ids outside ``0..K-1``."""
    flat = labels.reshape(-1)
    bad = (flat < 0) | ((flat >= num_classes) & (flat != ignore_index))
    if bool(bad.any()):
        ids = sorted(int(v) for v in torch.unique(flat[bad])[:10])
        raise ModelError(
            f"labels hold class ids {ids} outside the {num_classes} configured classes (0..{num_classes - 1}, "
            f"{ignore_index} = not annotated): check the class list of the data set against the labels"
        )


def class_frequencies(counts: torch.Tensor) -> torch.Tensor:
    """``f_c = a_c / Σ a`` (float64) from pixel counts per class."""
    counts = torch.as_tensor(counts, dtype=torch.float64)
    total = counts.sum()
    if total <= 0:
        raise ModelError("no annotated pixels: class frequencies (and loss weights) need at least one labelled pixel")
    return counts / total


def class_weights(frequencies: torch.Tensor | Iterable[float], epsilon: float = EPSILON) -> torch.Tensor:
    """``w_c = 1 / ln(ε + f_c)`` (float64)."""
    f = torch.as_tensor(frequencies, dtype=torch.float64)
    if bool(((f < 0) | (f > 1)).any()):
        raise ModelError(f"class frequencies must lie in [0, 1], got {f.tolist()}")
    return 1.0 / torch.log(epsilon + f)


class WeightedCrossEntropy(nn.Module):
    """Mean cross-entropy weighted by ``weight[target]`` over annotated pixels (0 when none is annotated)."""

    weight: torch.Tensor
    frequencies: torch.Tensor

    def __init__(
        self,
        weight: torch.Tensor | Iterable[float],
        ignore_index: int = IGNORE_INDEX,
        frequencies: torch.Tensor | Iterable[float] | None = None,
    ) -> None:
        super().__init__()
        w = torch.as_tensor(weight, dtype=torch.float32)
        self.register_buffer("weight", w.clone())
        f = torch.full_like(w, float("nan")) if frequencies is None else torch.as_tensor(frequencies)
        self.register_buffer("frequencies", f.to(torch.float32).clone())
        self.ignore_index = ignore_index

    @classmethod
    def from_frequencies(
        cls, frequencies: torch.Tensor | Iterable[float], epsilon: float = EPSILON, ignore_index: int = IGNORE_INDEX
    ) -> WeightedCrossEntropy:
        f = torch.as_tensor(frequencies, dtype=torch.float64)
        return cls(class_weights(f, epsilon), ignore_index=ignore_index, frequencies=f)

    @classmethod
    def from_labels(
        cls,
        labels: torch.Tensor | Iterable[torch.Tensor],
        num_classes: int,
        epsilon: float = EPSILON,
        ignore_index: int = IGNORE_INDEX,
    ) -> WeightedCrossEntropy:
        """Weights from the training labels' class frequencies."""
        counts = label_counts(labels, num_classes, ignore_index)
        return cls.from_frequencies(class_frequencies(counts), epsilon, ignore_index)

    def forward(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        target = target.long()
        total = F.cross_entropy(logits, target, weight=self.weight, ignore_index=self.ignore_index, reduction="sum")
        valid = target != self.ignore_index
        norm = (self.weight[target.clamp(0, len(self.weight) - 1)] * valid).sum()
        return total / norm.clamp_min(torch.finfo(total.dtype).tiny)
