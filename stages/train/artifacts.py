"""What a training leaves in its folder (the layout is :mod:`models.trained.folder`'s; loading it back is
:func:`models.trained.load_trained`), and the output folder's preparation.

<out>/best.ckpt    Lightning checkpoint of the best validation (wIoU for field, mIoU for glasshouse)
<out>/last.ckpt    the latest epoch's checkpoint (``--resume`` continues from it)
<out>/model.json   what the model is and how it was made: name, preset, classes, class frequencies and
                   weights, width, input size, spacing, odometry, best epoch and metrics, the config,
                   the input stores' fingerprints; written last, so its presence means "finished"
<out>/dvclive/     metrics per epoch (metrics.json, plots/metrics/**.tsv), params.yaml, plots/images/curves.png
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from data_schema.storage.atomic import atomic_write_text
from models.trained import BEST, LAST, MODEL_JSON
from models.trained.curves import DVCLIVE
from stages.train.errors import TrainError

#: Everything a training writes in its folder; anything else there makes a fresh run refuse the folder.
OWN = {MODEL_JSON, BEST, LAST, DVCLIVE}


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
                f"refusing to train into {out}: it holds files that are not a croptrail training's "
                f"({', '.join(foreign[:5])}). "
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
    atomic_write_text(path, json.dumps(data, indent=2, allow_nan=True) + "\n")
