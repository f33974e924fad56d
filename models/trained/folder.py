"""The layout of a trained folder and its ``model.json``, without torch: what a finished training leaves behind.

<folder>/best.ckpt    Lightning checkpoint of the best validation (wIoU for field, mIoU for glasshouse)
<folder>/last.ckpt    the latest epoch's checkpoint (``croptrail train --resume`` continues from it)
<folder>/model.json   what the model is and how it was made: name, preset, classes, class frequencies and weights,
                      width, input size, spacing, odometry, best epoch and metrics, the config, the input stores'
                      fingerprints; written last, so its presence means "finished"

The default pipeline keeps one folder per experiment and seed: ``<checkpoints>/<experiment>/seed<k>``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from models.trained.errors import TrainedModelError

MODEL_JSON = "model.json"
BEST = "best.ckpt"
LAST = "last.ckpt"
#: The model.json format this croptrail writes and reads.
FORMAT = 1


def seed_folder(seed: int) -> str:
    """The folder of one seed's training inside an experiment's folder."""
    return f"seed{seed}"


def check_seeds(value: list[int], where: str) -> list[int]:
    """A seed list: at least one seed, none twice, none negative (a ``ValueError`` paragraph otherwise, for configs)."""
    if not value:
        raise ValueError(
            f"{where} is empty: every experiment is trained once per seed, so at least one seed is needed "
            "(e.g. [0, 1, 2])"
        )
    duplicates = sorted({v for v in value if value.count(v) > 1})
    if duplicates:
        raise ValueError(
            f"{where} lists seed(s) {duplicates} more than once ({value}): each seed names one training folder "
            "(seed<k>) and one member of the mean over seeds; list each seed once"
        )
    negative = [v for v in value if v < 0]
    if negative:
        raise ValueError(f"{where} holds negative seed(s) {negative}: seeds are integers >= 0")
    return value


def read_meta(folder: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``model.json`` of a finished training folder; a :class:`TrainedModelError` naming what to do otherwise."""
    path = Path(folder) / MODEL_JSON
    if not path.exists():
        hint = (
            " It has a last.ckpt: the training did not finish; continue it with `croptrail train --resume`."
            if (Path(folder) / LAST).exists()
            else " Train one with `croptrail train --out " + str(folder) + "`."
        )
        raise TrainedModelError(f"{folder} holds no trained model ({MODEL_JSON} is missing).{hint}")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise TrainedModelError(f"{path} is not valid JSON ({exc}); re-run the training.") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise TrainedModelError(f"{path} has model format {found!r}; this croptrail reads format {FORMAT}. Re-train.")
    return meta
