"""The paper's sequence mode: each N-frame sample of sequences.zarr predicted on its own, exactly as evaluate does.

:func:`predict_samples` feeds a trained model the samples of one spacing mode and split through the very code path
``croptrail evaluate`` uses (``models.trained.network_dataset`` over the cached registration.zarr, a DataLoader in
sample order, :func:`models.trained.forward`, argmax of the logits), so its label maps are evaluate's, exactly; the
streaming mode (:mod:`stages.predict.stream`) can be compared with it on the same labelled frames.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import DataLoader

from data_schema.dataset import SequenceSource
from data_schema.predictions import encode_confidence
from data_schema.provenance import require_same_extract_run
from data_schema.raw import RawStore
from data_schema.registration import RegistrationStore
from data_schema.sequences import SequencesStore
from models.trained import check_classes, forward, is_registered, load_trained, network_dataset, rgb_resize_of
from stages.predict.errors import PredictError


@dataclass
class SamplePredictions:
    """The label map (and confidence) of the last, labelled frame of every sample of one spacing mode and split."""

    spacing: str
    split: str
    #: sample indices in sequences.zarr/<spacing>, in prediction order
    samples: NDArray[np.int64]
    #: recording name and labelled frame of each sample
    recordings: list[str]
    frames: NDArray[np.int64]
    #: [sample, h, w] class ids (argmax of the logits) and uint8 max softmax (stored / 255)
    label: NDArray[np.uint8]
    confidence: NDArray[np.uint8]
    #: [sample, h, w] the ground truth evaluate scores against (255 = not annotated), at the same size
    target: NDArray[np.uint8]
    #: frames per sample (N)
    length: int


def predict_samples(
    model: str | os.PathLike[str],
    raw: str,
    sequences: str,
    registration: str | None = None,
    *,
    spacing: str | None = None,
    split: str = "eval",
    odometry: str | None = None,
    size: tuple[int, int] | None = None,
    device: str | torch.device = "cpu",
    batch_size: int = 4,
) -> SamplePredictions:
    """Predictions of ``model`` on the samples of ``sequences/<spacing>`` (default: the spacing it was trained on) in
    ``split``; ST models read Δ of ``odometry`` (default: their training one) from ``registration``."""
    network, meta = load_trained(model, device)
    model_name = str(meta["model"])
    spacing = spacing or str(meta["spacing"])
    registered = is_registered(model_name)
    if registered and registration is None:
        raise PredictError(
            f"{model_name} is a spatial-temporal model: sequence mode reads the cached registration (Δ) of the "
            "samples; pass the registration store (`croptrail register`) of these stores."
        )
    raw_store, seq_store = RawStore.open(raw), SequencesStore.open(sequences)
    stores = [seq_store.store]
    if registered:
        assert registration is not None
        stores.append(RegistrationStore.open(registration).store)
    require_same_extract_run(raw_store.store, *stores)
    check_classes(model, meta, [r.attrs.class_names for r in raw_store.recordings()], raw_store.path)
    source = SequenceSource(
        raw, sequences, registration if registered else None, spacing, split, odometry or meta["odometry"] or "refined"
    )
    width, height = size or (int(meta["size"][0]), int(meta["size"][1]))
    dataset = network_dataset(source, model_name, (width, height), rgb_resize_of(meta))
    labels: list[NDArray[np.uint8]] = []
    confidences: list[NDArray[np.uint8]] = []
    targets: list[NDArray[np.uint8]] = []
    samples: list[int] = []
    names: list[str] = []
    loader: DataLoader[dict[str, Any]] = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    with torch.inference_mode():
        for batch in loader:
            frames = batch["frames"].to(device)
            shift = batch["shift"].to(device) if "shift" in batch else None
            depth = batch["target_depth"].to(device) if "target_depth" in batch else None
            logits = forward(network, model_name, frames, shift, depth)
            labels.append(logits.argmax(1).to(torch.uint8).cpu().numpy())
            confidences.append(encode_confidence(torch.softmax(logits, 1).amax(1).cpu().numpy()))
            targets.append(batch["label"].numpy().astype(np.uint8))  # int64 class ids and 255 (ignore)
            samples += [int(s) for s in batch["sample"]]
            names += list(batch["recording"])
    frames_of = dataset.frames[np.asarray(samples, dtype=np.int64), -1] if samples else np.zeros(0, np.int64)
    return SamplePredictions(
        spacing=spacing,
        split=split,
        samples=np.asarray(samples, dtype=np.int64),
        recordings=names,
        frames=np.asarray(frames_of, dtype=np.int64),
        label=np.concatenate(labels) if labels else np.zeros((0, height, width), np.uint8),
        confidence=np.concatenate(confidences) if confidences else np.zeros((0, height, width), np.uint8),
        target=np.concatenate(targets) if targets else np.zeros((0, height, width), np.uint8),
        length=int(dataset.frames.shape[1]),
    )
