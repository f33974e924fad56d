"""A contact sheet of simulated frames (RGB, depth, labels) for a person to look at."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: must precede the pyplot import below
import matplotlib.pyplot as plt  # noqa: E402  # after matplotlib.use, on purpose
import numpy as np
from numpy.typing import NDArray

from stages.simulate.config import SimulateConfig

CLASS_COLOURS = {
    "field": np.array([[60, 40, 30], [40, 200, 60], [230, 60, 60]], dtype=np.uint8),
    "glasshouse": np.array([[60, 60, 60], [250, 140, 20]], dtype=np.uint8),
}
CLASS_NAMES = {"field": ["background", "crop", "weed"], "glasshouse": ["background", "fruit"]}


def contact_sheet(frames: list[dict[str, NDArray[Any]]], config: SimulateConfig, path: Path) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    n = max(1, len(frames))
    fig, axes = plt.subplots(3, n, figsize=(3.2 * n, 7.5), squeeze=False)
    palette = CLASS_COLOURS[config.preset]
    for col, frame in enumerate(frames):
        depth = frame["depth"].astype(np.float32) / 1000.0
        axes[0, col].imshow(frame["rgb"])
        shown = axes[1, col].imshow(np.where(depth > 0, depth, np.nan), cmap="turbo")
        fig.colorbar(shown, ax=axes[1, col], fraction=0.04, label="depth [m] (white = hole)")
        axes[2, col].imshow(palette[np.clip(frame["label"], 0, len(palette) - 1)])
        axes[0, col].set_title(f"frame {col + 1}/{n}")
    for row, name in enumerate(("RGB", "depth", "labels: " + ", ".join(CLASS_NAMES[config.preset]))):
        axes[row, 0].set_ylabel(name)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"croptrail simulate --preset {config.preset} (seed {config.seed}, {config.width}x{config.height})")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)
