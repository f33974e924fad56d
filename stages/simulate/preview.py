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


#: Depth colour scale of the sheet: these percentiles of every frame's valid depth (one scale for all frames).
DEPTH_PERCENTILES = (0.5, 99.5)


def contact_sheet(frames: list[dict[str, NDArray[Any]]], config: SimulateConfig, path: Path) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = contact_sheet_figure(frames, config)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)


def depth_range(frames: list[dict[str, NDArray[Any]]]) -> tuple[float, float]:
    """(low, high) depth in metres of the sheet's one colour scale (percentiles of every frame's valid depth)."""
    valid = [f["depth"][f["depth"] > 0].astype(np.float64) / 1000.0 for f in frames]
    values = np.concatenate(valid) if valid else np.zeros(0)
    if not values.size:
        return 0.0, 1.0
    lo, hi = np.percentile(values, DEPTH_PERCENTILES)
    return float(lo), float(max(hi, lo + 1e-3))


def contact_sheet_figure(frames: list[dict[str, NDArray[Any]]], config: SimulateConfig) -> Any:
    """RGB, depth and labels of a few frames: each column titled with its frame index and time, one depth colour
    scale (and colour bar, metres) for every frame, and a key of the class colours by name."""
    from matplotlib.patches import Patch

    n = max(1, len(frames))
    fig, axes = plt.subplots(3, n, figsize=(3.2 * n + 1.2, 7.9), squeeze=False, layout="constrained")
    palette = CLASS_COLOURS[config.preset]
    names = CLASS_NAMES[config.preset]
    lo, hi = depth_range(frames)
    shown = None
    for col, frame in enumerate(frames):
        depth = frame["depth"].astype(np.float32) / 1000.0
        axes[0, col].imshow(frame["rgb"])
        shown = axes[1, col].imshow(np.where(depth > 0, depth, np.nan), cmap="turbo", vmin=lo, vmax=hi)
        axes[2, col].imshow(palette[np.clip(frame["label"], 0, len(palette) - 1)])
        title = f"frame {int(frame['frame'])}" if "frame" in frame else f"frame {col + 1}/{n}"
        if "frame" in frame:
            title += f" (t = {int(frame['frame']) / config.fps:.2f} s)"
        axes[0, col].set_title(title, fontsize=10)
        if "labelled" in frame:
            every = f"published every {config.label_every} frames"
            published = "labels published" if bool(frame["labelled"]) else f"labels not published ({every})"
            axes[2, col].set_title(published, fontsize=8)
    if shown is not None:
        fig.colorbar(
            shown,
            ax=list(axes.ravel()),
            shrink=0.3,
            pad=0.01,
            label="depth [m], one scale\nfor all frames (white = hole)",
        )
    for row, name in enumerate(("RGB", "depth", "labels (true classes)")):
        axes[row, 0].set_ylabel(name)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    key = [Patch(facecolor=palette[k] / 255.0, edgecolor="black", lw=0.5, label=c) for k, c in enumerate(names)]
    fig.legend(handles=key, loc="outside lower center", ncol=len(key), fontsize=9, title="class colours")
    fig.suptitle(f"croptrail simulate --preset {config.preset} (seed {config.seed}, {config.width}x{config.height})")
    return fig
