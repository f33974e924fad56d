"""``dvclive/plots/images/curves.png``: losses and validation IoUs over the training steps, from dvclive's own TSVs,
titled with the experiment and seed, the checkpoint train keeps as best (``best.ckpt``) marked."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from models.trained.curves import Series, read_series


def best_x(series: Series, monitor: str, best: dict[str, Any]) -> float:
    """Where the best checkpoint lies on the plot's step axis: the logged point of ``monitor`` holding the best
    value (dvclive's step counts from 0, the checkpoint's optimizer steps from 1), else the checkpoint's step."""
    value = float(best["metrics"].get(monitor, math.nan))
    xs, ys = series.get(monitor, ([], []))
    for x, y in zip(xs, ys, strict=True):
        if math.isclose(x, float(best["step"]) - 1, abs_tol=0.5) and math.isclose(y, value, rel_tol=1e-6):
            return x
    for x, y in zip(xs, ys, strict=True):
        if math.isclose(y, value, rel_tol=1e-6):
            return x
    return float(best["step"])


def curves_figure(
    series: Series, experiment: str, seed: int, monitor: str, best: dict[str, Any] | None, budget: str = ""
) -> Any:
    """Left: the losses; right: the validation IoUs (percent). The title names the experiment and seed (and the
    budget); the best checkpoint (``best``: a History entry, epoch, step and metrics) is a dashed line on both
    panels and a star on its ``monitor`` curve, its epoch, step and value in the legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 4.0), layout="constrained")
    for name, (xs, ys) in series.items():
        if name.endswith("loss"):
            left.plot(xs, ys, marker=".", label=name)
        elif name.startswith("val/"):
            right.plot(xs, [100 * y for y in ys], marker=".", label=name.replace("val/", ""))
    metric = monitor.replace("val/", "")
    if best is not None and monitor in best["metrics"]:
        x = best_x(series, monitor, best)
        value = 100 * float(best["metrics"][monitor])
        text = f"best checkpoint: epoch {best['epoch']}, after {best['step']} optimizer steps, {metric} {value:.1f} %"
        for ax in (left, right):
            ax.axvline(x, color="black", ls="--", lw=1, label=text if ax is right else "best checkpoint")
        right.plot([x], [value], "*", color="black", ms=13, zorder=5, label=f"best.ckpt (by validation {metric})")
    left.set(xlabel="step (dvclive)", ylabel="weighted cross-entropy", title="loss")
    right.set(xlabel="step (dvclive)", ylabel="IoU [%]", title="validation")
    for ax in (left, right):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.suptitle(f"training curves: {experiment}, seed {seed}" + (f" ({budget})" if budget else ""))
    return fig


def plot_curves(
    dvclive: Path, experiment: str, seed: int, monitor: str, best: dict[str, Any] | None, budget: str = ""
) -> None:
    """Write :func:`curves_figure` of the run's dvclive folder to ``<dvclive>/plots/images/curves.png`` (nothing
    when dvclive logged nothing)."""
    import matplotlib.pyplot as plt

    series = read_series(dvclive)
    if not series:
        return
    fig = curves_figure(series, experiment, seed, monitor, best, budget)
    images = dvclive / "plots" / "images"
    images.mkdir(parents=True, exist_ok=True)
    fig.savefig(images / "curves.png", dpi=90)
    plt.close(fig)
