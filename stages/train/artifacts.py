"""What a training leaves in its folder, and how ``croptrail evaluate`` (or anyone) loads it back.

<out>/best.ckpt    Lightning checkpoint of the best validation (wIoU for field, mIoU for glasshouse)
<out>/last.ckpt    the latest epoch's checkpoint (``--resume`` continues from it)
<out>/model.json   what the model is and how it was made: name, preset, classes, class frequencies and
                   weights, width, input size, spacing, odometry, best epoch and metrics, the config,
                   the input stores' fingerprints; written last, so its presence means "finished"
<out>/dvclive/     metrics per epoch (metrics.json, plots/metrics/**.tsv), params.yaml, plots/images/curves.png
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from torch import nn

from stages.train.errors import TrainError
from stages.train.module import build_network

MODEL_JSON = "model.json"
BEST = "best.ckpt"
LAST = "last.ckpt"
DVCLIVE = "dvclive"
#: Everything a training writes in its folder; anything else there makes a fresh run refuse the folder.
OWN = {MODEL_JSON, BEST, LAST, DVCLIVE}
FORMAT = 1


def prepare_out_dir(out: Path, resume: bool) -> Path | None:
    """Make ``out`` ready; returns the checkpoint to resume from (or None for a fresh run).

    A fresh run clears a previous training's files but refuses a folder holding anything else, so that a typo in
    ``--out`` cannot delete a user's files.
    """
    if out.exists() and not out.is_dir():
        raise TrainError(
            f"--out {out} is a file; training writes a folder (best.ckpt, last.ckpt, model.json, dvclive/)."
        )
    last = out / LAST
    if resume and last.exists():
        return last
    if out.exists():
        # hidden files are left alone: .gitignore (DVC writes one beside its outputs), our own .model.json.tmp
        foreign = sorted(p.name for p in out.iterdir() if p.name not in OWN and not p.name.startswith("."))
        if foreign:
            raise TrainError(
                f"refusing to train into {out}: it holds files that are not a croptrail training's ({', '.join(foreign[:5])}). "
                "Choose another --out folder or remove them yourself."
            )
        for name in OWN:
            path = out / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return None


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON atomically (temporary file in the same folder, then rename)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=True) + "\n")
    os.replace(tmp, path)


def read_meta(folder: str | os.PathLike[str]) -> dict[str, Any]:
    path = Path(folder) / MODEL_JSON
    if not path.exists():
        hint = (
            " It has a last.ckpt: the training did not finish; continue it with `croptrail train --resume`."
            if (Path(folder) / LAST).exists()
            else " Train one with `croptrail train --out " + str(folder) + "`."
        )
        raise TrainError(f"{folder} holds no trained model ({MODEL_JSON} is missing).{hint}")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise TrainError(f"{path} is not valid JSON ({exc}); re-run the training.") from None
    if meta.get("format") != FORMAT:
        raise TrainError(
            f"{path} has model format {meta.get('format')!r}; this croptrail reads format {FORMAT}. Re-train."
        )
    return meta


def load_state(checkpoint: Path, map_location: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """The network's weights (without the ``model.`` prefix of the LightningModule) from a Lightning checkpoint."""
    if not checkpoint.exists():
        raise TrainError(f"{checkpoint} is missing; the training folder is incomplete. Re-run the training.")
    try:
        ckpt = torch.load(checkpoint, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for damaged files
        raise TrainError(f"{checkpoint} cannot be read ({type(exc).__name__}: {exc}); re-run the training.") from None
    state = ckpt.get("state_dict", {})
    weights = {k[len("model.") :]: v for k, v in state.items() if k.startswith("model.")}
    if not weights:
        raise TrainError(
            f"{checkpoint} holds no network weights (no 'model.*' entries); it is not a croptrail checkpoint."
        )
    return weights


def load_trained(
    folder: str | os.PathLike[str], device: str | torch.device = "cpu", checkpoint: str = BEST
) -> tuple[nn.Module, dict[str, Any]]:
    """``(network in eval mode on device, model.json contents)`` of a finished training folder.

    The network is the bare ``nn.Module`` (``UNet``, ``DeepLabV3`` or ``RecurrentSegmenter``); call it through
    :func:`stages.train.experiments.forward` (``meta["model"]`` names it) or use its streaming ``step``.
    """
    meta = read_meta(folder)
    network = build_network(meta["hparams"])
    weights = load_state(Path(folder) / checkpoint, map_location="cpu")
    missing, unexpected = network.load_state_dict(weights, strict=False)
    if missing or unexpected:
        raise TrainError(
            f"{Path(folder) / checkpoint} does not fit the network model.json describes (missing {list(missing)[:4]}, "
            f"unexpected {list(unexpected)[:4]}); the folder mixes two trainings. Re-run the training."
        )
    return network.to(device).eval(), meta
