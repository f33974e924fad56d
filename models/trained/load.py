"""Loading a trained folder back into a network: the network model.json describes, with the best checkpoint's weights.

The checkpoint is read with ``weights_only=True`` (no pickled code runs) and checked to be a croptrail one that fits
the described network, so that a folder mixing two trainings fails with one paragraph instead of a torch traceback.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from models.base import SegmentationBackbone
from models.recurrent import RecurrentSegmenter, build_model
from models.trained.errors import TrainedModelError
from models.trained.folder import BEST, read_meta


def build_network(hparams: Mapping[str, Any]) -> nn.Module:
    """The bare network described by a training's hyper-parameters (LightningModule hparams or model.json)."""
    return build_model(
        hparams["model_name"],
        int(hparams["num_classes"]),
        hparams["preset"],
        float(hparams["width"]),
        levels=None if hparams.get("levels") is None else tuple(hparams["levels"]),
        gate=hparams.get("gate", "sigmoid"),
        rounding=hparams.get("rounding", "round"),
        output_stride=int(hparams.get("output_stride", 16)),  # trainings before stride 8 was the default
        atrous_rates=None if hparams.get("atrous_rates") is None else tuple(int(r) for r in hparams["atrous_rates"]),
    )


def check_input_size(network: nn.Module, height: int, width: int) -> None:
    """A :class:`~models.errors.ModelError` saying which sizes work when ``network`` cannot take ``width x height``."""
    backbone = network.backbone if isinstance(network, RecurrentSegmenter) else network
    if not isinstance(backbone, SegmentationBackbone):
        raise TrainedModelError(f"{type(network).__name__} is not a croptrail segmentation network")
    backbone.check_input_size(height, width)


def load_state(checkpoint: Path, map_location: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """The network's weights (without the ``model.`` prefix of the LightningModule) from a Lightning checkpoint."""
    if not checkpoint.exists():
        raise TrainedModelError(f"{checkpoint} is missing; the training folder is incomplete. Re-run the training.")
    try:
        ckpt = torch.load(checkpoint, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for damaged files
        raise TrainedModelError(
            f"{checkpoint} cannot be read ({type(exc).__name__}: {exc}); re-run the training."
        ) from None
    state = ckpt.get("state_dict", {}) if isinstance(ckpt, dict) else {}
    weights = {k[len("model.") :]: v for k, v in state.items() if k.startswith("model.")}
    if not weights:
        raise TrainedModelError(
            f"{checkpoint} holds no network weights (no 'model.*' entries); it is not a croptrail checkpoint."
        )
    return weights


def load_trained(
    folder: str | os.PathLike[str], device: str | torch.device = "cpu", checkpoint: str = BEST
) -> tuple[nn.Module, dict[str, Any]]:
    """``(network in eval mode on device, model.json contents)`` of a finished training folder.

    The network is the bare ``nn.Module`` (``UNet``, ``DeepLabV3`` or ``RecurrentSegmenter``); call it through
    :func:`models.trained.forward` (``meta["model"]`` names it) or use its streaming ``step``.
    """
    meta = read_meta(folder)
    network = build_network(meta["hparams"])
    weights = load_state(Path(folder) / checkpoint, map_location="cpu")
    missing, unexpected = network.load_state_dict(weights, strict=False)
    if missing or unexpected:
        raise TrainedModelError(
            f"{Path(folder) / checkpoint} does not fit the network model.json describes (missing {list(missing)[:4]}, "
            f"unexpected {list(unexpected)[:4]}); the folder mixes two trainings. Re-run the training."
        )
    return network.to(device).eval(), meta
