"""Batched inference over a dataset of network-sized samples: the one loop evaluate and the registration test run.

A batch of samples goes through :func:`models.trained.identity.forward` (which feeds each of the six models what it
takes) under ``torch.inference_mode``; the caller gets the arg-max label maps on the CPU beside the batch they came
from, in dataset order, and counts what it needs (confusion matrices, kept panels).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from models.metrics import confusion_matrix
from models.trained.identity import forward


def predictions(
    network: nn.Module,
    model_name: str,
    dataset: Dataset[dict[str, Any]],
    batch_size: int,
    device: torch.device,
    num_workers: int = 0,
) -> Iterator[tuple[torch.Tensor, dict[str, Any]]]:
    """(label maps ``[B, H, W]`` int64 on the CPU, the batch) for every batch of ``dataset``, in order."""
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
    with torch.inference_mode():
        for batch in loader:
            frames = batch["frames"].to(device)
            shift = batch["shift"].to(device) if "shift" in batch else None
            depth = batch["target_depth"].to(device) if "target_depth" in batch else None
            yield forward(network, model_name, frames, shift, depth).argmax(1).cpu(), batch


def batches(dataset: Dataset[dict[str, Any]], batch_size: int) -> int:
    """How many batches :func:`predictions` yields (for a progress bar)."""
    return -(-len(dataset) // batch_size)  # type: ignore[arg-type]  # map-style datasets have a length


def sample_confusions(
    network: nn.Module,
    model_name: str,
    dataset: Dataset[dict[str, Any]],
    classes: int,
    batch_size: int,
    device: torch.device,
    on_batch: Callable[[dict[str, Any]], None] | None = None,
) -> np.ndarray:
    """``[samples, K, K]`` int64 confusion matrices M[gt, pred] (label 255 ignored), one per sample in order.
    ``on_batch(batch)`` sees every batch as it passes, so a caller that also needs the inputs (the registration
    test's Δ) reads the samples once."""
    matrices = []
    for preds, batch in predictions(network, model_name, dataset, batch_size, device):
        for b in range(len(preds)):
            matrices.append(confusion_matrix(preds[b], batch["label"][b], classes).numpy())
        if on_batch is not None:
            on_batch(batch)
    return np.stack(matrices).astype(np.int64) if matrices else np.zeros((0, classes, classes), np.int64)
