"""Streaming (unbounded history, state carried frame to frame) against the paper's N-frame sequence mode.

Both are scored on the same labelled frames of one split, against the same ground truth at the network size (the
labels the sequence dataset serves, so that both modes are judged on identical pixels), with the shared scores and
the paired percentile bootstrap over images (:class:`models.trained.scoring.ImageBootstrap`: one trained model, no
training randomness enters): one set of resampled images for both modes, so the interval of their difference is
paired. A labelled frame drawn in several samples (random
spacing) counts each of its sequence-mode samples, summed per image as evaluate does; streaming predicts the frame
once, and that one prediction is counted once per image.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from data_schema.predictions import PredictionsStore
from data_schema.storage.atomic import atomic_directory
from data_schema.store import read
from models.metrics import confusion_matrix
from models.trained import DISPLAY, read_meta
from models.trained.scoring import METRIC, Estimate, Evaluation, ImageBootstrap, Unit
from stages.predict.errors import PredictError
from stages.predict.samples import SamplePredictions, predict_samples

STREAMING = "streaming"
SEQUENCE = "sequence"


@dataclass(frozen=True)
class ModeComparison:
    """Scores of both modes (fractions), their paired difference, and what they were computed on."""

    model: str
    metric: str
    split: str
    spacing: str
    images: int
    samples: int
    streaming: Estimate
    sequence: Estimate
    difference: Estimate
    iou: dict[str, dict[str, float | None]]
    sequence_length: int

    def to_json(self) -> dict[str, Any]:
        return {
            "model": self.model,
            "metric": self.metric,
            "split": self.split,
            "spacing": self.spacing,
            "images": self.images,
            "samples": self.samples,
            "sequence_length": self.sequence_length,
            "streaming": self.streaming.to_json(),
            "sequence": self.sequence.to_json(),
            "streaming_minus_sequence": self.difference.to_json(),
            "iou_per_class": self.iou,
        }


def compare_modes(
    model: str | Path,
    predictions: str,
    raw: str,
    sequences: str,
    registration: str | None,
    *,
    split: str = "eval",
    resamples: int = 1000,
    seed: int = 0,
    confidence: float = 0.95,
    device: str = "cpu",
) -> ModeComparison:
    """Score the streaming predictions in ``predictions`` and the sequence mode of ``model`` on ``split``."""
    meta = read_meta(model)
    metric = METRIC.get(str(meta.get("preset")), "miou")  # evaluate's metric of the preset (the paper's)
    classes, weights = [str(c) for c in meta["classes"]], [float(w) for w in meta["class_weights"]]
    seq = predict_samples(model, raw, sequences, registration, split=split, device=device)
    if not len(seq.samples):
        raise PredictError(f"{sequences} has no {split!r} samples of spacing {seq.spacing!r}: nothing to compare on.")
    streamed = _streamed_labels(PredictionsStore.open(predictions), seq)
    images = sorted({(name, int(frame)) for name, frame in zip(seq.recordings, seq.frames, strict=True)})
    k = len(classes)
    sequence_matrices = np.stack([_matrix(p, t, k) for p, t in zip(seq.label, seq.target, strict=True)])
    first = {image: i for i, image in reversed(list(enumerate(zip(seq.recordings, seq.frames.tolist(), strict=True))))}
    streaming_matrices = np.stack([_matrix(streamed[first[im]], seq.target[first[im]], k) for im in images])

    def evaluation(name: str, matrices: np.ndarray, of: list[tuple[str, int]]) -> Evaluation:
        return Evaluation(
            name=name,
            model=str(meta["model"]),
            train_spacing=str(meta["spacing"]),
            test_spacing=seq.spacing,
            odometry=meta.get("odometry"),
            classes=classes,
            weights=weights,
            sample_matrices=matrices,
            images=of,
        )

    sample_images = [(name, int(frame)) for name, frame in zip(seq.recordings, seq.frames, strict=True)]
    stream_unit = Unit([evaluation(STREAMING, streaming_matrices, images)])
    sequence_unit = Unit([evaluation(SEQUENCE, sequence_matrices, sample_images)])
    bootstrap = ImageBootstrap(images, resamples, seed, confidence, metric)
    iou = {
        mode: {c: (None if np.isnan(v) else round(100 * v, 2)) for c, v in zip(classes, unit.iou, strict=True)}
        for mode, unit in ((STREAMING, stream_unit), (SEQUENCE, sequence_unit))
    }
    return ModeComparison(
        model=DISPLAY.get(str(meta["model"]), str(meta["model"])),
        metric=metric,
        split=split,
        spacing=seq.spacing,
        images=len(images),
        samples=len(seq.samples),
        streaming=bootstrap.estimate(stream_unit),
        sequence=bootstrap.estimate(sequence_unit),
        difference=bootstrap.difference(stream_unit, sequence_unit),
        iou=iou,
        sequence_length=int(seq.length),
    )


def _matrix(prediction: np.ndarray, target: np.ndarray, k: int) -> np.ndarray:
    counts: np.ndarray = confusion_matrix(torch.from_numpy(prediction), torch.from_numpy(target), k).numpy()
    return counts


def _streamed_labels(store: PredictionsStore, seq: SamplePredictions) -> list[np.ndarray]:
    """The streamed label map of each sample's labelled frame (a clear error where streaming did not cover it)."""
    out: list[np.ndarray] = []
    cache: dict[str, np.ndarray] = {}
    for name, frame in zip(seq.recordings, seq.frames.tolist(), strict=True):
        if name not in store:
            raise PredictError(
                f"{store.path} has no predictions for recording {name!r}, which holds {seq.split!r} samples; run "
                "`croptrail predict` over those recordings (--split) before comparing."
            )
        if name not in cache:
            cache[name] = read(store.recording(name).label)
        labels = cache[name]
        if labels.shape[1:] != seq.label.shape[1:]:
            raise PredictError(
                f"{store.path}/{name} holds {labels.shape[2]}x{labels.shape[1]} label maps, the sequence mode "
                f"predicts {seq.label.shape[2]}x{seq.label.shape[1]}: run both at the same --size."
            )
        out.append(labels[frame])
    return out


def write_comparison(comparison: ModeComparison, report: str | Path) -> Path:
    """``modes.json`` and ``modes.md`` in the ``report`` folder, replaced together (atomically)."""
    with atomic_directory(Path(report)) as tmp:
        (tmp / "modes.json").write_text(json.dumps(comparison.to_json(), indent=2) + "\n")
        (tmp / "modes.md").write_text(markdown(comparison))
    return Path(report)


def _pct(value: float) -> str:
    return "n/a" if np.isnan(value) else f"{100 * value:.1f}"


def markdown(c: ModeComparison) -> str:
    def cell(e: Estimate) -> str:
        return f"{_pct(e.mean)} [{_pct(e.lo)}, {_pct(e.hi)}]"

    verdict = (
        "the interval of the difference excludes 0"
        if c.difference.excludes_zero
        else "the interval of the difference includes 0: the two modes are not told apart on these images"
    )
    return (
        f"# Streaming vs sequence mode — {c.model}, {c.split} split\n\n"
        f"{c.metric} in %, 95 % paired bootstrap intervals over the {c.images} labelled {c.split} images "
        f"({c.samples} sequence-mode samples of spacing `{c.spacing}`, N = {c.sequence_length}).\n\n"
        "| mode | history | " + c.metric + " |\n|---|---|---|\n"
        f"| streaming | every earlier frame of the recording, state carried | {cell(c.streaming)} |\n"
        f"| sequence (paper) | the sample's N = {c.sequence_length} frames | {cell(c.sequence)} |\n"
        f"| streaming − sequence | paired by image | {cell(c.difference)} |\n\n"
        f"Reading: {verdict}. Both modes see Δ of the same pose source; streaming computes it on the fly from the "
        "poses, sequence mode reads the cached registration.zarr (equal values, see tests/test_predict.py).\n"
    )
