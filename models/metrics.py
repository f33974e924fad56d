"""Segmentation metrics from the data-set-level confusion matrix (Smitt et al. 2022, §IV-D).

The confusion matrix ``M[gt, pred]`` is summed over the whole evaluation set (not averaged per image), then
``IoU_c = M_cc / (Σ_p M_cp + Σ_g M_gc - M_cc)``, ``mIoU`` = mean over classes and
``wIoU = Σ w_c IoU_c / Σ w_c`` with the loss weights ``w_c = 1/ln(1.02 + f_c)``. A class that appears neither
in the labels nor in the predictions has an undefined IoU (NaN) and is left out of the means.
:class:`ConfusionMatrix` is a torchmetrics ``Metric``, so Lightning sums it across DDP processes.
"""

from __future__ import annotations

import torch
from torchmetrics import Metric

from models.losses import IGNORE_INDEX, check_label_range


def iou_per_class(matrix: torch.Tensor) -> torch.Tensor:
    """IoU per class ``[K]`` (float64, NaN where the class is absent from labels and predictions)."""
    m = matrix.to(torch.float64)
    tp = torch.diagonal(m)
    union = m.sum(0) + m.sum(1) - tp
    return torch.where(union > 0, tp / union.clamp_min(1), torch.full_like(tp, float("nan")))


def mean_iou(matrix: torch.Tensor) -> torch.Tensor:
    return torch.nanmean(iou_per_class(matrix))


def weighted_iou(matrix: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``Σ w_c IoU_c / Σ w_c`` over the classes with a defined IoU."""
    iou = iou_per_class(matrix)
    w = torch.as_tensor(weights, dtype=torch.float64, device=iou.device)
    defined = ~torch.isnan(iou)
    return (w * iou.nan_to_num(0.0))[defined].sum() / w[defined].sum()


def confusion_matrix(
    preds: torch.Tensor, target: torch.Tensor, num_classes: int, ignore_index: int = IGNORE_INDEX
) -> torch.Tensor:
    """``M[gt, pred]`` (int64) of one batch; ``preds`` are class ids ``[...]`` or logits ``[B, K, ...]``."""
    if preds.is_floating_point():
        preds = preds.argmax(dim=1)
    if preds.shape != target.shape:
        raise ValueError(f"predictions {list(preds.shape)} and labels {list(target.shape)} differ in shape")
    target = target.reshape(-1).long()
    preds = preds.reshape(-1).long()
    keep = target != ignore_index
    target, preds = target[keep], preds[keep]
    check_label_range(target, num_classes, ignore_index)
    return torch.bincount(target * num_classes + preds, minlength=num_classes**2).reshape(num_classes, num_classes)


class ConfusionMatrix(Metric):
    """Accumulates the data-set-level confusion matrix; ``compute()`` gives ``iou``, ``miou``, ``wiou``, ``matrix``.

    ``weights`` (the loss weights) are needed for ``wiou``; without them ``wiou`` is NaN.
    """

    full_state_update = False
    matrix: torch.Tensor

    def __init__(self, num_classes: int, weights: torch.Tensor | None = None, ignore_index: int = IGNORE_INDEX) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.weights = None if weights is None else torch.as_tensor(weights, dtype=torch.float64)
        self.add_state("matrix", default=torch.zeros(num_classes, num_classes, dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, preds: torch.Tensor, target: torch.Tensor) -> None:
        self.matrix += confusion_matrix(preds, target, self.num_classes, self.ignore_index).to(self.matrix.device)

    def compute(self) -> dict[str, torch.Tensor]:
        iou = iou_per_class(self.matrix)
        nan = torch.tensor(float("nan"), dtype=torch.float64)
        return {
            "iou": iou,
            "miou": torch.nanmean(iou),
            "wiou": nan if self.weights is None else weighted_iou(self.matrix, self.weights),
            "matrix": self.matrix.clone(),
        }
