"""Experiment names: ``<model>-<spacing>[-<odometry>]`` <-> (model, spacing, pose source).

One string names one training (a DVC matrix item, a folder under ``checkpoints/<preset>/``, a table cell of
``croptrail evaluate``): ``st-atte-random-refined`` is ST-Atte trained on random spacing with Δ from the refined
poses, ``t-gru-regular`` is T-GRU trained on regular spacing. Only the spatial-temporal (``st-``) models use
odometry, so only their names carry it; left out, it is ``refined`` (the paper's RGB-D odometry). The spacing
is any group name of ``sequences.zarr`` (it may contain ``-``); the odometry is one of the pose sources of
``poses.zarr``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from models.recurrent import MODEL_NAMES
from stages.register.config import POSE_SOURCES
from stages.train.errors import TrainError

#: Pose source of an ST model whose experiment name gives none (the paper's refined RGB-D odometry).
DEFAULT_ODOMETRY = "refined"
#: Display names (paper's Tables I-III).
DISPLAY = {
    "unet": "UNet (BL)",
    "deeplabv3": "DeepLabV3",
    "t-gru": "T-GRU",
    "st-gru": "ST-GRU",
    "t-atte": "T-Atte",
    "st-atte": "ST-Atte",
}


def is_still(model: str) -> bool:
    """A still-image model (UNet, DeepLabV3): it sees the last frame only."""
    return MODEL_NAMES[model] is None


def is_registered(model: str) -> bool:
    """A spatial-temporal model: it needs Δ (a registration store and a pose source)."""
    spec = MODEL_NAMES[model]
    return spec is not None and spec[1]


@dataclass(frozen=True)
class Experiment:
    model: str
    spacing: str
    #: pose source of Δ; None for models that use no registration
    odometry: str | None = None

    def __post_init__(self) -> None:
        if self.model not in MODEL_NAMES:
            raise TrainError(f"unknown model {self.model!r}: choose one of {', '.join(MODEL_NAMES)}")
        if is_registered(self.model):
            if self.odometry is None:
                object.__setattr__(self, "odometry", DEFAULT_ODOMETRY)
            if self.odometry not in POSE_SOURCES:
                raise TrainError(f"unknown odometry {self.odometry!r}: choose one of {', '.join(POSE_SOURCES)}")
        else:
            object.__setattr__(self, "odometry", None)  # T and still-image models use no registration
        if not self.spacing:
            raise TrainError("an experiment needs a spacing mode (a group of sequences.zarr, e.g. random or regular)")

    @property
    def name(self) -> str:
        return f"{self.model}-{self.spacing}" + (f"-{self.odometry}" if self.odometry else "")

    @property
    def registered(self) -> bool:
        return is_registered(self.model)

    @property
    def still(self) -> bool:
        return is_still(self.model)


def parse_experiment(name: str) -> Experiment:
    """``st-atte-random-wheel`` -> Experiment("st-atte", "random", "wheel"); a clear error for anything else."""
    text = name.strip()
    model = next((m for m in sorted(MODEL_NAMES, key=len, reverse=True) if text.startswith(m + "-")), None)
    if model is None:
        raise TrainError(
            f"experiment {name!r} does not start with a model name: write <model>-<spacing>[-<odometry>] with model one of "
            f"{', '.join(MODEL_NAMES)} (e.g. st-atte-random-refined, unet-random, t-gru-regular)"
        )
    rest = text[len(model) + 1 :]
    odometry = None
    head, _, tail = rest.rpartition("-")
    if head and tail in POSE_SOURCES:
        rest, odometry = head, tail
    if odometry is not None and not is_registered(model):
        raise TrainError(
            f"experiment {name!r}: {model} uses no registration, so its name takes no odometry; write {model}-{rest}"
        )
    return Experiment(model, rest, odometry)


def forward(
    model: nn.Module,
    model_name: str,
    frames: torch.Tensor,
    shift: torch.Tensor | None = None,
    target_depth: torch.Tensor | None = None,
) -> torch.Tensor:
    """Logits of the last frame of ``frames [B, N, 3, H, W]`` for any of the six models.

    Still-image models see the last frame only; T models the sequence without Δ; ST models the sequence and Δ
    (``shift [B, N-1, H, W, 2]``, ``target_depth [B, N-1, H, W]`` at the frames' resolution).
    """
    if is_still(model_name):
        return model(frames[:, -1])
    if is_registered(model_name):
        if shift is None or target_depth is None:
            raise TrainError(f"{model_name} needs the registration (shift, target_depth) of every frame pair")
        return model(frames, shift, target_depth)
    return model(frames)
