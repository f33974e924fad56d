"""The resolution limit of DeepLabV3's head at a network input size: what a network whose logits live on the
H/stride x W/stride map (bilinearly upsampled to the input, as models.deeplab does) can reach when nothing else
holds it back.

For every labelled frame of a raw store (labels resized to the network input by nearest neighbour, as training
does; ignored pixels left out) free per-image logits on the coarse map are fitted to the labels themselves by Adam
on the training's loss (cross-entropy weighted by 1/ln(1.02 + f), paper Eq. 9), then scored: per-class IoU of the
argmax over all frames. It is an estimate of the head's limit, not a strict bound on IoU (the loss is not the IoU):
a trained network may land a point or two either side of it. Printed for output strides 16 and 8, side by side.

    .venv/bin/python benchmarks/bench_deeplab_ceiling.py data/glasshouse/raw.zarr [--size 64x48] [--steps 300]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from data_schema.raw import RawStore
from data_schema.spec import UNLABELED
from models.metrics import confusion_matrix, iou_per_class, mean_iou


def labels_of(raw: str, width: int, height: int) -> tuple[torch.Tensor, list[str]]:
    store = RawStore.open(raw)
    frames = []
    names: list[str] = []
    for recording in store.recordings():
        labelled = np.asarray(recording.labeled[:])
        names = list(recording.attrs.class_names)
        for label in np.asarray(recording.label[:])[labelled]:
            frames.append(cv2.resize(label, (width, height), interpolation=cv2.INTER_NEAREST))
    if not frames:
        raise SystemExit(f"{raw} holds no labelled frame")
    return torch.from_numpy(np.stack(frames).astype(np.int64)), names


def ceiling(labels: torch.Tensor, classes: int, stride: int, steps: int) -> tuple[list[float], float]:
    n, height, width = labels.shape
    counts = torch.bincount(labels[labels != UNLABELED], minlength=classes).double()
    weights = (1.0 / torch.log(1.02 + counts / counts.sum())).float()
    logits = torch.zeros(n, classes, height // stride, width // stride, requires_grad=True)
    optimiser = torch.optim.Adam([logits], lr=0.5)
    target = labels.clone()
    target[target == UNLABELED] = -100
    for _ in range(steps):
        optimiser.zero_grad()
        up = F.interpolate(logits, size=(height, width), mode="bilinear", align_corners=False)
        loss = F.cross_entropy(up, target, weight=weights, ignore_index=-100)
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        pred = F.interpolate(logits, size=(height, width), mode="bilinear", align_corners=False).argmax(1)
    matrix = confusion_matrix(pred, labels, classes)
    return [float(v) for v in iou_per_class(matrix)], float(mean_iou(matrix))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("raw")
    parser.add_argument("--size", default="64x48", help="network input WxH")
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    labels, names = labels_of(args.raw, width, height)
    classes = int(labels[labels != UNLABELED].max()) + 1
    torch.manual_seed(0)
    print(f"{args.raw}: {len(labels)} labelled frames at {width}x{height}, {classes} classes {names}")
    for stride in (16, 8):
        iou, miou = ceiling(labels, classes, stride, args.steps)
        cells = ", ".join(f"{names[k] if k < len(names) else k} {100 * v:.1f}" for k, v in enumerate(iou))
        grid = f"{width // stride}x{height // stride}"
        print(f"output stride {stride:2d} ({grid} logits): IoU {cells}; mIoU {100 * miou:.1f}")


if __name__ == "__main__":
    main()
