"""Loss weights, weighted cross-entropy and the confusion-matrix metrics against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from models.errors import ModelError
from models.losses import WeightedCrossEntropy, class_frequencies, class_weights, label_counts
from models.metrics import ConfusionMatrix, confusion_matrix, iou_per_class, mean_iou, weighted_iou

#: The authors' hard-coded weights (reference-notes.md): 1/ln(1.02 + f) with f_bg taken as 1.0.
REFERENCE = {
    "bg": 1.4222778260019158,
    "pepper": 8.192990066269548,
    "crop": 18.099156678443368,
    "weed": 9.652930311746358,
}

# gt rows x pred columns of this batch, by hand: (0,0) (0,1) (1,1) (1,2) (2,2); the 255 pixel is ignored
TARGET = torch.tensor([[[0, 0, 1], [1, 2, 255]]])
PRED = torch.tensor([[[0, 1, 1], [2, 2, 0]]])
MATRIX = torch.tensor([[1, 1, 0], [0, 1, 1], [0, 0, 1]])
IOU = [1 / 2, 1 / 3, 1 / 2]  # tp / (row + column - tp)


def test_class_weight_formula_reproduces_the_reference_values() -> None:
    assert class_weights([1.0]).item() == pytest.approx(REFERENCE["bg"], abs=1e-12)
    assert round(class_weights([1.0]).item(), 4) == 1.4223
    for name in ("pepper", "crop", "weed"):  # the frequency each weight stands for, and back
        f = math.exp(1 / REFERENCE[name]) - 1.02
        assert 0 < f < 0.2
        assert class_weights([f]).item() == pytest.approx(REFERENCE[name], rel=1e-12)
    w = class_weights([0.0, 0.01, 0.5, 1.0])
    assert w[0].item() == pytest.approx(1 / math.log(1.02)) and bool((w.diff() < 0).all())  # rarer weighs more


def test_frequencies_from_labels_skip_unannotated_pixels_and_reject_unknown_ids() -> None:
    labels = [torch.tensor([[0, 0, 255], [1, 255, 0]]), torch.tensor([[2, 0]])]
    counts = label_counts(labels, 3)
    assert counts.tolist() == [4, 1, 1]
    assert class_frequencies(counts).tolist() == pytest.approx([4 / 6, 1 / 6, 1 / 6])
    with pytest.raises(ModelError, match=r"class ids \[3, 7\]"):
        label_counts(torch.tensor([0, 3, 7, 255]), 3)
    with pytest.raises(ModelError, match="no annotated pixels"):
        class_frequencies(label_counts(torch.full((2, 2), 255), 3))


def test_weighted_cross_entropy_matches_the_formula() -> None:
    torch.manual_seed(0)
    logits = torch.randn(1, 3, 2, 3)
    loss = WeightedCrossEntropy.from_labels(TARGET, 3)
    w = class_weights(class_frequencies(torch.tensor([2, 2, 1]))).float()
    torch.testing.assert_close(loss.weight, w)
    logp = logits.log_softmax(1)
    pixels = [(i, j) for i in range(2) for j in range(3) if TARGET[0, i, j] != 255]
    num = sum(-w[TARGET[0, i, j]] * logp[0, TARGET[0, i, j], i, j] for i, j in pixels)
    den = sum(w[TARGET[0, i, j]] for i, j in pixels)
    torch.testing.assert_close(loss(logits, TARGET), num / den)
    assert set(loss.state_dict()) == {"weight", "frequencies"}  # saved with the model

    logits.requires_grad_(True)
    empty = loss(logits, torch.full_like(TARGET, 255))  # no annotated pixel: 0, not NaN
    empty.backward()
    assert empty.item() == 0.0 and torch.isfinite(logits.grad).all()


def test_confusion_matrix_and_ious_by_hand() -> None:
    matrix = confusion_matrix(PRED, TARGET, 3)
    assert torch.equal(matrix, MATRIX)
    assert iou_per_class(matrix).tolist() == pytest.approx(IOU)
    assert mean_iou(matrix).item() == pytest.approx(sum(IOU) / 3)
    w = [REFERENCE["bg"], REFERENCE["crop"], REFERENCE["weed"]]
    assert weighted_iou(matrix, torch.tensor(w)).item() == pytest.approx(
        sum(a * b for a, b in zip(w, IOU, strict=True)) / sum(w)
    )

    logits = torch.nn.functional.one_hot(PRED, 3).permute(0, 3, 1, 2).float()  # logits are argmaxed
    assert torch.equal(confusion_matrix(logits, TARGET, 3), MATRIX)


def test_absent_classes_are_left_out_of_the_means() -> None:
    matrix = confusion_matrix(PRED, TARGET, 4)  # class 3 is neither labelled nor predicted
    iou = iou_per_class(matrix)
    assert math.isnan(iou[3].item())
    assert mean_iou(matrix).item() == pytest.approx(sum(IOU) / 3)
    assert weighted_iou(matrix, torch.tensor([1.0, 1.0, 1.0, 100.0])).item() == pytest.approx(sum(IOU) / 3)


def test_metric_accumulates_over_the_data_set_not_per_image() -> None:
    metric = ConfusionMatrix(3, weights=torch.tensor([1.0, 2.0, 3.0]))
    metric.update(PRED, TARGET)
    second_pred, second_target = torch.tensor([[[1, 1], [1, 0]]]), torch.tensor([[[1, 1], [1, 1]]])
    metric.update(second_pred, second_target)
    scores = metric.compute()
    total = MATRIX + torch.tensor([[0, 0, 0], [1, 3, 0], [0, 0, 0]])
    assert torch.equal(scores["matrix"], total)
    dataset_iou = [1 / 3, 4 / 7, 1 / 2]  # from the summed matrix
    assert scores["iou"].tolist() == pytest.approx(dataset_iou)
    assert scores["miou"].item() == pytest.approx(sum(dataset_iou) / 3)
    assert scores["wiou"].item() == pytest.approx((dataset_iou[0] + 2 * dataset_iou[1] + 3 * dataset_iou[2]) / 6)
    per_image = (mean_iou(MATRIX) + mean_iou(confusion_matrix(second_pred, second_target, 3))) / 2
    assert scores["miou"].item() != pytest.approx(per_image.item())  # averaging per image would differ
    metric.reset()
    assert int(metric.matrix.sum()) == 0
    with pytest.raises(ModelError, match=r"class ids \[5\]"):
        metric.update(torch.zeros(1, 2, dtype=torch.long), torch.tensor([[5, 0]]))
