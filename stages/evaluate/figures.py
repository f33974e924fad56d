"""PNG figures of the evaluation: qualitative panels in the style of the paper's Fig. 5, and Table I as bars.

Qualitative panel, one row per eval sample: the (last, labelled) RGB frame, the ground truth (classes in
colour, not-annotated pixels grey), then each model's prediction over the dimmed frame: correct pixels green and
wrong ones red wherever the ground truth or the prediction is not background (correctly predicted background
is left uncoloured, as are pixels without annotation). The title gives the image's score and its change
against the baseline (UNet) on the same image.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from data_schema.spec import UNLABELED
from models.trained import DISPLAY
from stages.evaluate.tables import METRIC_LABEL, PAPER, PAPER_DATASET, Tables, training_note

#: Ground-truth colours per class id (0 = background: none).
CLASS_COLOURS = [None, (0.0, 0.75, 1.0), (1.0, 0.45, 0.0), (1.0, 0.9, 0.0), (0.8, 0.3, 1.0), (0.3, 1.0, 0.8)]
CORRECT = np.array([0.1, 0.85, 0.1])
WRONG = np.array([0.95, 0.1, 0.1])
DIM = 0.45
ALPHA = 0.7
#: Height (percent) of the row of the paper's figures in table1.png, above the bars' values.
PAPER_ROW = 99.0


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def ground_truth_overlay(rgb: np.ndarray, label: np.ndarray) -> np.ndarray:
    out = rgb * DIM + (1 - DIM) * rgb.mean(axis=-1, keepdims=True) * 0.5
    for k, colour in enumerate(CLASS_COLOURS):
        if colour is None:
            continue
        mask = label == k
        out[mask] = (1 - ALPHA) * out[mask] + ALPHA * np.array(colour)
    out[label == UNLABELED] = 0.5 * out[label == UNLABELED] + 0.25
    clipped: np.ndarray = np.clip(out, 0, 1)
    return clipped


def correctness_overlay(rgb: np.ndarray, label: np.ndarray, pred: np.ndarray, background: int = 0) -> np.ndarray:
    """Correct (green) / wrong (red) where ground truth or prediction is a foreground class."""
    out = rgb * DIM
    annotated = label != UNLABELED
    shown = annotated & ((label != background) | (pred != background))
    correct = shown & (pred == label)
    wrong = shown & (pred != label)
    out[correct] = (1 - ALPHA) * out[correct] + ALPHA * CORRECT
    out[wrong] = (1 - ALPHA) * out[wrong] + ALPHA * WRONG
    return np.clip(out, 0, 1)


def qualitative(
    path: Path,
    rgb: Sequence[np.ndarray],
    labels: Sequence[np.ndarray],
    captions: Sequence[str],
    columns: Sequence[tuple[str, Sequence[np.ndarray], Sequence[float]]],
    baseline: Sequence[float] | None,
    classes: Sequence[str],
    metric: str,
) -> Any:
    """``columns``: (model, predictions per row, per-image score per row); ``baseline``: the UNet's scores.

    The caption is wrapped to the figure's width (a test checks that every text lies inside the figure); the
    figure is returned (closed) so that a caller can check its texts."""
    plt = _plt()
    rows, cols = len(rgb), 2 + len(columns)
    h, w = labels[0].shape
    cell = 2.3
    fig, axes = plt.subplots(rows, cols, figsize=(cell * cols, cell * h / w * rows + 0.9), squeeze=False)
    name = METRIC_LABEL[metric].split()[0]
    for r in range(rows):
        axes[r, 0].imshow(rgb[r])
        axes[r, 0].set_ylabel(captions[r], fontsize=7)
        axes[r, 1].imshow(ground_truth_overlay(rgb[r], labels[r]))
        for c, (model, preds, scores) in enumerate(columns):
            axes[r, 2 + c].imshow(correctness_overlay(rgb[r], labels[r], preds[r]))
            score = 100 * scores[r]
            text = f"{name} {score:.1f}" if not math.isnan(score) else f"{name} –"
            if baseline is not None and model != "unet" and not math.isnan(baseline[r]) and not math.isnan(score):
                delta = score - 100 * baseline[r]
                text += f" ({'+' if delta >= 0 else '−'}{abs(delta):.1f})"
            axes[r, 2 + c].set_title(text, fontsize=7, pad=2)
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_title("RGB (last frame)", fontsize=8, pad=2)
    axes[0, 1].set_title("ground truth", fontsize=8, pad=2)
    for c, (model, _, _) in enumerate(columns):  # the model's name above its first panel's score (a title:
        # tight_layout keeps titles inside the figure, which free text above the axes it does not)
        ax = axes[0, 2 + c]
        ax.set_title(f"{DISPLAY.get(model, model)}\n{ax.get_title()}", fontsize=8, pad=2)
    legend = ", ".join(f"{n}: {_colour_name(k)}" for k, n in enumerate(classes) if k and k < len(CLASS_COLOURS))
    caption = (
        f"Ground truth: {legend}; pixels without a label (ignored in scoring) are shown in plain grey, the "
        f"RGB underneath dimmed elsewhere. Models: green = correct, red = wrong (where ground truth or prediction "
        f"is not {classes[0]}); above each panel the per-image {name} and, in brackets, its change against UNet."
    )
    fig_width = fig.get_size_inches()[0]
    per_line = max(40, int(fig_width * 72 / (7 * 0.55)))  # ~0.55 em per character of a 7 pt sans-serif font
    lines = textwrap.wrap(caption, per_line)
    fig.text(0.01, 0.005, "\n".join(lines), fontsize=7, va="bottom")
    caption_height = (len(lines) * 7 * 1.3 / 72 + 0.05) / fig.get_size_inches()[1]  # 7 pt lines, 1.3 spacing
    fig.tight_layout(rect=(0, caption_height, 1, 1), h_pad=0.6, w_pad=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return fig


def _colour_name(k: int) -> str:
    return {1: "blue", 2: "orange", 3: "yellow", 4: "violet", 5: "teal"}.get(k, "?")


def table1_bars(path: Path, tables: Tables) -> None:
    """Write :func:`table1_figure` to ``path`` (nothing when Table I is empty)."""
    fig = table1_figure(tables)
    if fig is None:
        return
    fig.savefig(path, dpi=110)
    _plt().close(fig)


def _table1_legend(tables: Tables, model: str) -> str:
    """A model's legend entry: its cell, its change against the baseline UNet (``*``: decided), the paper's figure."""
    est = tables.cell(tables.table1[model])
    label = f"{DISPLAY[model]}: {100 * est.mean:.1f} ± {100 * est.half:.1f}"
    base = tables.table1.get("unet")
    if base is not None and model != "unet":
        d = tables.diff(tables.table1[model], base)
        label += f" (Δ_BL {100 * d.mean:+.1f} ± {100 * d.half:.1f}{'*' if d.marked else ''})"
    return label + f"; paper {PAPER['table1'][tables.preset][model]:.1f}"


def _table1_title(tables: Tables) -> str:
    """What the figure shows, over how many seeds and images, and whether any claim can be decided from it."""
    name, paper_name = METRIC_LABEL[tables.metric].split()[0], PAPER_DATASET[tables.preset]
    seeds = max(tables.cell(u).seeds for u in tables.table1.values())
    title = (
        f"Table I ({tables.preset}, trained and tested on {tables.spacing} spacing)\nmean of {seeds} seed(s), "
        f"{name} ± 95 % interval over seeds and {tables.bootstrap.recordings} {tables.split!r} recordings "
        f"({len(tables.bootstrap.images)} images); dashed: the paper's {paper_name} {name}"
    )
    reason = tables.bootstrap.undecidable_reason(seeds)
    if reason:
        title += f"\nno claim can be decided: {reason}"
    if tables.in_sample:
        title = f"IN-SAMPLE: the {tables.split!r} split the models were trained/validated on\n" + title
    return title


def table1_figure(tables: Tables) -> Any:
    """Per-class IoU, mIoU and wIoU of the Table I models as grouped bars (means over seeds), each bar with its value;
    the preset's metric with its 95 % bootstrap interval as error bars and the paper's figure of each model marked
    (dashed); in the legend each model's cell as mean ± interval, its change against the baseline UNet (BL, ``*``:
    the paired interval excludes 0) and the paper's figure; below, what the models are (width, input size and
    training budget from their model.json) beside how the paper trained. ``None`` when Table I is empty."""
    plt = _plt()
    models = list(tables.table1)
    if not models:
        return None
    units = tables.table1
    classes = units[models[0]].classes
    groups = [*classes, "mIoU", "wIoU"]
    values = np.array([[*units[m].iou, units[m].miou, units[m].wiou] for m in models]) * 100
    metric_column = len(classes) + (1 if tables.metric == "wiou" else 0)
    fig, ax = plt.subplots(figsize=(max(7.0, 1.3 + 1.1 * len(groups) * max(1, len(models)) / 4), 5.4))
    width = 0.8 / len(models)
    x = np.arange(len(groups))
    name = METRIC_LABEL[tables.metric].split()[0]
    paper_name = PAPER_DATASET[tables.preset]
    paper = PAPER["table1"][tables.preset]
    rotate = len(models) > 3
    for k, model in enumerate(models):
        est = tables.cell(units[model])
        offsets = x + (k - (len(models) - 1) / 2) * width
        bars = ax.bar(offsets, np.nan_to_num(values[k]), width, label=_table1_legend(tables, model))
        top = values[k].copy()
        if not (math.isnan(est.lo) or math.isnan(est.hi)):
            ax.errorbar(
                offsets[metric_column],
                100 * est.mean,
                yerr=[[100 * (est.mean - est.lo)], [100 * (est.hi - est.mean)]],
                color="black",
                capsize=2,
                lw=1,
            )
            top[metric_column] = max(top[metric_column], 100 * est.hi)
        for column, (xi, v, t) in enumerate(zip(offsets, values[k], top, strict=True)):
            ax.text(
                xi,
                np.nan_to_num(t) + 1.0,
                "–" if math.isnan(v) else f"{v:.1f}",
                ha="center",
                va="bottom",
                fontsize=6,
                rotation=90 if rotate else 0,
                color=bars.patches[0].get_facecolor(),
                zorder=4,
                bbox={"facecolor": "white", "alpha": 0.75, "lw": 0, "pad": 0.3} if column == metric_column else None,
            )
        ax.hlines(
            paper[model],
            offsets[metric_column] - width / 2,
            offsets[metric_column] + width / 2,
            colors="black",
            linestyles="--",
            lw=1.4,
            label=f"paper {paper_name} {name} (Smitt et al. 2022, Table I)" if k == 0 else None,
        )
        ax.text(  # in a row at the top, clear of the bars' own values
            offsets[metric_column],
            PAPER_ROW,
            f"{paper[model]:.1f}",
            ha="center",
            va="top",
            fontsize=6,
            style="italic",
            rotation=90 if rotate else 0,
        )
    ax.text(
        x[metric_column] - 0.45,
        PAPER_ROW,
        f"paper {paper_name}:",
        ha="right",
        va="top",
        fontsize=6,
        style="italic",
    )
    ax.set_xticks(x, [f"IoU {g}" if g in classes else g for g in groups], fontsize=8)
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.set_title(_table1_title(tables), fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(
        fontsize=6,
        ncol=2,
        title=f"{name} ours vs paper. BL = baseline (UNet); Δ_BL = change against it, paired by seed and "
        "recording (* its interval excludes 0 and the data can decide)",
        title_fontsize=6,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.08),
    )
    evaluations = [ev for unit in units.values() for ev in unit.evaluations]
    note = textwrap.fill(training_note(evaluations, tables.preset) + ".", 150)
    fig.text(0.5, 0.01, note, ha="center", va="bottom", fontsize=6.5, style="italic")
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return fig


@dataclass(frozen=True)
class TrainingCurve:
    """One training's curves: training loss and the monitored validation metric against optimizer steps."""

    seed: int
    loss: tuple[list[float], list[float]]
    metric: tuple[list[float], list[float]]
    converged: bool | None


def _band(curves: list[tuple[list[float], list[float]]], points: int = 60) -> tuple[np.ndarray, ...] | None:
    """Seed mean and min-max band on a common step grid (the steps every seed reached)."""
    usable = [(np.asarray(x, float), np.asarray(y, float)) for x, y in curves if len(x) >= 2]
    if not usable:
        return None
    lo, hi = max(x.min() for x, _ in usable), min(x.max() for x, _ in usable)
    if hi <= lo:
        return None
    grid = np.linspace(lo, hi, points)
    values = np.stack([np.interp(grid, x, y) for x, y in usable])
    return grid, values.mean(0), values.min(0), values.max(0)


def learning_curves(path: Path, preset: str, metric: str, curves: dict[str, list[TrainingCurve]]) -> None:
    """``learning_curves.png``: per experiment, the validation metric (left axis, %) and the training loss (right
    axis) against step, the seed mean as a line and the seeds' range as a band; the title says whether every seed
    converged by the rule (models.trained.convergence)."""
    if not curves:
        return
    plt = _plt()
    names = list(curves)
    cols = min(4, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False, layout="constrained")
    label = METRIC_LABEL[metric].split()[0]
    for ax in axes.ravel()[len(names) :]:
        ax.axis("off")
    for ax, name in zip(axes.ravel(), names, strict=False):
        runs = curves[name]
        val = _band([c.metric for c in runs])
        loss = _band([c.loss for c in runs])
        if val is not None:
            grid, mean, low, high = val
            ax.fill_between(grid, 100 * low, 100 * high, color="tab:blue", alpha=0.25, lw=0)
            ax.plot(grid, 100 * mean, color="tab:blue", label=f"validation {label}")
        ax.set_ylabel(f"validation {label} [%]", color="tab:blue", fontsize=8)
        twin = ax.twinx()
        if loss is not None:
            grid, mean, low, high = loss
            twin.fill_between(grid, low, high, color="tab:orange", alpha=0.2, lw=0)
            twin.plot(grid, mean, color="tab:orange", label="training loss")
        twin.set_ylabel("training loss", color="tab:orange", fontsize=8)
        verdicts = [c.converged for c in runs]
        state = (
            "converged"
            if all(v is True for v in verdicts)
            else f"NOT converged ({sum(v is not True for v in verdicts)}/{len(verdicts)} seeds)"
        )
        ax.set_title(f"{name} ({len(runs)} seed{'s' if len(runs) != 1 else ''}): {state}", fontsize=9)
        ax.set_xlabel("optimizer step", fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        twin.tick_params(labelsize=7)
    fig.suptitle(
        f"Learning curves, {preset} preset: seed mean (line) and range (band); validation {label} left, training loss "
        "right",
        fontsize=11,
    )
    fig.savefig(path, dpi=80)
    plt.close(fig)
