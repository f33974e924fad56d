"""What a model is, by name: a still-image model, a temporal one, or a spatial-temporal (registered) one.

These facts decide what a model is fed (the last frame only; the sequence; the sequence and Δ) and how the tables
name it. They follow from ``models.recurrent.MODEL_NAMES``, so a new model is described in one place.
"""

from __future__ import annotations

import torch
from torch import nn

from models.recurrent import MODEL_NAMES
from models.trained.errors import TrainedModelError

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


def forward(
    model: nn.Module,
    model_name: str,
    frames: torch.Tensor,
    shift: torch.Tensor | None = None,
    target_depth: torch.Tensor | None = None,
    return_all: bool = False,
) -> torch.Tensor:
    """Logits of the last frame of ``frames [B, N, 3, H, W]`` for any of the six models.

    Still-image models see the last frame only; T models the sequence without Δ; ST models the sequence and Δ
    (``shift [B, N-1, H, W, 2]``, ``target_depth [B, N-1, H, W]`` at the frames' resolution). ``return_all``:
    the logits of every frame ``[B, N, K, H, W]`` (recurrent models only; a still model has no per-frame logits
    of a sequence, so asking is a :class:`TrainedModelError`).
    """
    logits: torch.Tensor
    if return_all and is_still(model_name):
        raise TrainedModelError(
            f"return_all asks for the logits of every frame of a sequence, but {model_name} is a still-image model "
            "that sees the last frame only; run it on each frame (frames[:, t]) instead, or use a recurrent model"
        )
    if is_still(model_name):
        logits = model(frames[:, -1])
    elif is_registered(model_name):
        if shift is None or target_depth is None:
            raise TrainedModelError(f"{model_name} needs the registration (shift, target_depth) of every frame pair")
        logits = model(frames, shift, target_depth, return_all=return_all)
    else:
        logits = model(frames, return_all=return_all)
    return logits
