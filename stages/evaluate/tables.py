"""The paper's tables from evaluation results: which evaluation fills which cell, their statistics and markdown.

Scores are percentages of the preset's metric (field: wIoU, SB20-like; glasshouse: mIoU, BUP20-like). The
paper's own figures (Smitt et al. 2022, Tables I-III) are printed beside them for comparison: field against
SB20, glasshouse against BUP20.

One *evaluation* is one trained folder (one experiment, one seed) tested on one spacing mode; a *unit* is one
experiment on one test spacing, over its seeds. A cell is the unit's mean over seeds of the data-set-level score,
with the spread (standard deviation) over seeds and a 95 % percentile bootstrap interval over eval images: the
labelled eval frames are resampled with replacement, the same resampled index sets for every model, and the
data-set-level score recomputed from the resampled images' summed confusion matrices (then averaged over seeds).
Differences (against UNet, ST minus T, random minus regular, refined minus wheel) use the same resamples, so
they are paired by image; a difference whose interval excludes 0 is marked (bold). The interval covers the
choice of eval images, not training randomness: that is what the seed spread shows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction
from functools import cached_property
from typing import Any

import numpy as np
import torch

from models.metrics import iou_per_class
from models.trained import DISPLAY, is_registered

#: Row order of the paper's tables.
TABLE1_MODELS = ("unet", "deeplabv3", "t-gru", "st-gru", "t-atte", "st-atte")
TABLE2_MODELS = ("t-gru", "t-atte", "st-gru", "st-atte")
TABLE3_MODELS = ("st-gru", "st-atte")
METRIC = {"field": "wiou", "glasshouse": "miou"}
METRIC_LABEL = {"wiou": "wIoU [%]", "miou": "mIoU [%]"}
PAPER_DATASET = {"field": "SB20", "glasshouse": "BUP20"}
#: How the paper trained (§IV-E and its Table of data sets): full-width networks at the camera resolution.
PAPER_TRAINING = {"field": "full-width (1.0) networks at 640x480", "glasshouse": "full-width (1.0) networks at 704x416"}
PAPER_EPOCHS = 500
#: The paper's figures: field = SB20 (wIoU), glasshouse = BUP20 (mIoU).
PAPER: dict[str, dict[str, dict[str, Any]]] = {
    "table1": {
        "glasshouse": {"unet": 75.1, "deeplabv3": 73.6, "t-gru": 75.0, "st-gru": 77.5, "t-atte": 74.4, "st-atte": 77.7},
        "field": {"unet": 73.3, "deeplabv3": 74.6, "t-gru": 76.2, "st-gru": 75.3, "t-atte": 77.5, "st-atte": 78.0},
    },
    "table2": {
        "glasshouse": {"t-gru": (76.3, 72.9), "t-atte": (75.9, 72.0), "st-gru": (76.6, 76.2), "st-atte": (75.3, 74.6)},
        "field": {"t-gru": (74.3, 71.0), "t-atte": (76.7, 75.0), "st-gru": (75.8, 74.8), "st-atte": (75.5, 75.7)},
    },
    "table3": {
        "glasshouse": {"st-gru": (77.2, 77.5), "st-atte": (77.3, 77.7)},
        "field": {"st-gru": (74.1, 75.3), "st-atte": (75.3, 78.0)},
    },
}


@dataclass
class Evaluation:
    """One trained folder (one experiment, one seed) tested on one spacing mode of the eval split."""

    name: str
    model: str
    train_spacing: str
    test_spacing: str
    odometry: str | None
    classes: list[str]
    weights: list[float]
    #: per-sample confusion matrices M[gt, pred] [samples, K, K] and each sample's image (recording, labelled frame)
    sample_matrices: np.ndarray
    images: list[tuple[str, int]]
    seed: int = 0
    best_epoch: int = -1
    steps: int = -1
    #: how the model was trained (its model.json): channel width multiplier, network input (W, H), and the
    #: training length asked for (``budget``: steps, epochs, batches_per_epoch)
    width: float = float("nan")
    size: tuple[int, int] | None = None
    budget: dict[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> str:
        return f"{self.name}/seed{self.seed}@{self.test_spacing}"

    @property
    def unit_key(self) -> str:
        return f"{self.name}@{self.test_spacing}"

    @property
    def samples(self) -> int:
        return len(self.images)

    @property
    def matrix(self) -> np.ndarray:
        total: np.ndarray = self.sample_matrices.sum(0)
        return total

    @property
    def iou(self) -> list[float]:
        return [float(v) for v in iou_per_class(torch.as_tensor(self.matrix))]

    @property
    def miou(self) -> float:
        return float(scores(self.matrix, self.weights, "miou"))

    @property
    def wiou(self) -> float:
        return float(scores(self.matrix, self.weights, "wiou"))

    def score(self, metric: str) -> float:
        return self.wiou if metric == "wiou" else self.miou

    def per_image(self, metric: str) -> list[float]:
        """Each sample's own score (its own confusion matrix; NaN where it has no annotated pixel)."""
        return [float(v) for v in scores(self.sample_matrices, self.weights, metric)]

    def to_json(self, metric: str) -> dict[str, Any]:
        return {
            "name": self.name,
            "seed": self.seed,
            "model": self.model,
            "train_spacing": self.train_spacing,
            "test_spacing": self.test_spacing,
            "odometry": self.odometry,
            "samples": self.samples,
            "best_epoch": self.best_epoch,
            "steps": self.steps,
            "classes": self.classes,
            "class_weights": self.weights,
            "confusion_matrix": self.matrix.tolist(),
            "iou": {c: _pct(v) for c, v in zip(self.classes, self.iou, strict=True)},
            "miou": _pct(self.miou),
            "wiou": _pct(self.wiou),
            "per_image": [_pct(v) for v in self.per_image(metric)],
        }


def class_iou(matrices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(IoU per class, defined)`` of confusion matrices ``[..., K, K]`` (``M[gt, pred]``); a class with no
    pixel in ground truth or prediction is undefined (IoU 0 there, masked by ``defined``)."""
    m = np.asarray(matrices, dtype=np.float64)
    tp = np.diagonal(m, axis1=-2, axis2=-1)
    union = m.sum(-1) + m.sum(-2) - tp
    defined = union > 0
    return np.where(defined, tp / np.maximum(union, 1), 0.0), defined


def scores(matrices: np.ndarray, weights: list[float] | np.ndarray, metric: str) -> np.ndarray:
    """mIoU or wIoU (fractions) of confusion matrices ``[..., K, K]`` (NaN where no class is defined)."""
    iou, defined = class_iou(matrices)
    with np.errstate(invalid="ignore", divide="ignore"):
        if metric == "wiou":
            w = np.broadcast_to(np.asarray(weights, dtype=np.float64), iou.shape)
            weighted: np.ndarray = (w * iou * defined).sum(-1) / (w * defined).sum(-1)
            return weighted
        mean: np.ndarray = (iou * defined).sum(-1) / defined.sum(-1)
        return mean


def resample_counts(n: int, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """``[resamples, n]``: how often each of ``n`` images is drawn in each bootstrap resample. One such draw set
    shared by every model makes the bootstrap paired by image."""
    if n == 0:
        return np.zeros((resamples, 0), np.float64)
    draws = rng.integers(0, n, size=(resamples, n))
    return np.stack([np.bincount(d, minlength=n) for d in draws]).astype(np.float64)


def percentile_interval(values: np.ndarray, confidence: float) -> tuple[float, float]:
    """Percentile interval of bootstrap values, NaNs left out (``(nan, nan)`` when none is left)."""
    values = np.asarray(values, dtype=np.float64)
    values = values[~np.isnan(values)]
    if not len(values):
        return float("nan"), float("nan")
    tail = 100 * (1 - confidence) / 2
    lo, hi = np.percentile(values, [tail, 100 - tail])
    return float(lo), float(hi)


@dataclass
class Unit:
    """One experiment tested on one spacing mode: its evaluations, one per seed."""

    evaluations: list[Evaluation]

    def __post_init__(self) -> None:
        assert self.evaluations
        first = self.evaluations[0]
        self.name, self.model, self.train_spacing = first.name, first.model, first.train_spacing
        self.test_spacing, self.odometry, self.classes = first.test_spacing, first.odometry, first.classes

    @property
    def key(self) -> str:
        return f"{self.name}@{self.test_spacing}"

    @property
    def seeds(self) -> list[int]:
        return [ev.seed for ev in self.evaluations]

    def score(self, metric: str) -> float:
        """Mean over seeds of the data-set-level score."""
        return float(np.mean([ev.score(metric) for ev in self.evaluations]))

    def spread(self, metric: str) -> float:
        """Standard deviation over seeds (NaN with one seed)."""
        values = [ev.score(metric) for ev in self.evaluations]
        return float(np.std(values, ddof=1)) if len(values) > 1 else float("nan")

    @property
    def iou(self) -> list[float]:
        """Per-class IoU, mean over the seeds where the class is defined (NaN where it never is)."""
        values = np.array([ev.iou for ev in self.evaluations], dtype=np.float64)
        defined = ~np.isnan(values)
        sums = np.where(defined, values, 0.0).sum(0)
        counts = defined.sum(0)
        return [float(s / c) if c else float("nan") for s, c in zip(sums, counts, strict=True)]

    @property
    def miou(self) -> float:
        return self.score("miou")

    @property
    def wiou(self) -> float:
        return self.score("wiou")


@dataclass(frozen=True)
class Estimate:
    """A cell: mean over seeds, its 95 % bootstrap interval over eval images, the spread over seeds (fractions)."""

    mean: float
    lo: float
    hi: float
    sd: float
    seeds: int

    @property
    def half(self) -> float:
        return (self.hi - self.lo) / 2

    @property
    def excludes_zero(self) -> bool:
        return bool(self.lo > 0 or self.hi < 0)

    def to_json(self) -> dict[str, Any]:
        return {
            "mean": _pct(self.mean),
            "lo": _pct(self.lo),
            "hi": _pct(self.hi),
            "sd_seeds": _pct(self.sd),
            "seeds": self.seeds,
            "excludes_0": self.excludes_zero,
        }


class Bootstrap:
    """Paired percentile bootstrap over eval images: one set of resampled image indices for every unit."""

    def __init__(self, images: list[tuple[str, int]], resamples: int, seed: int, confidence: float, metric: str):
        self.images = images
        self.index = {im: k for k, im in enumerate(images)}
        self.metric = metric
        self.confidence = confidence
        self.resamples = resamples
        rng = np.random.default_rng(np.random.SeedSequence([seed, len(images)]))
        #: [B, n]: how often each image is in each resample
        self.weights = resample_counts(len(images), resamples, rng)
        self._cache: dict[str, tuple[float, np.ndarray]] = {}

    def image_matrices(self, ev: Evaluation) -> np.ndarray:
        """[n images, K, K]: the samples of each image summed (random spacing may draw several per image)."""
        k = ev.sample_matrices.shape[-1]
        out = np.zeros((len(self.images), k, k), np.int64)
        rows = np.array([self.index[im] for im in ev.images], dtype=np.int64)
        np.add.at(out, rows, ev.sample_matrices)
        return out

    def distribution(self, unit: Unit) -> tuple[float, np.ndarray]:
        """(point estimate, [B] resampled estimates) of the unit's mean over seeds."""
        if unit.key not in self._cache:
            point = unit.score(self.metric)
            per_seed = []
            for ev in unit.evaluations:
                m = self.image_matrices(ev).astype(np.float64)
                resampled = np.einsum("bn,nij->bij", self.weights, m)
                per_seed.append(scores(resampled, ev.weights, self.metric))
            with np.errstate(invalid="ignore"):
                self._cache[unit.key] = (point, np.nanmean(np.stack(per_seed), 0) if per_seed else np.zeros(0))
        return self._cache[unit.key]

    def _interval(self, values: np.ndarray) -> tuple[float, float]:
        return percentile_interval(values, self.confidence)

    def estimate(self, unit: Unit) -> Estimate:
        point, dist = self.distribution(unit)
        lo, hi = self._interval(dist)
        return Estimate(point, lo, hi, unit.spread(self.metric), len(unit.evaluations))

    def difference(self, a: Unit, b: Unit) -> Estimate:
        """``a - b``, paired by image (the same resamples)."""
        pa, da = self.distribution(a)
        pb, db = self.distribution(b)
        lo, hi = self._interval(da - db)
        spread = float("nan")
        if len(a.evaluations) > 1 and len(a.evaluations) == len(b.evaluations):
            spread = float(
                np.std(
                    [
                        x.score(self.metric) - y.score(self.metric)
                        for x, y in zip(a.evaluations, b.evaluations, strict=False)
                    ],
                    ddof=1,
                )
            )
        return Estimate(pa - pb, lo, hi, spread, min(len(a.evaluations), len(b.evaluations)))


def _pct(value: float) -> float | None:
    return None if value is None or math.isnan(value) else round(100.0 * value, 2)


#: ST model -> its T twin (the paper's claim: registering the state helps).
TWINS = {"st-gru": "t-gru", "st-atte": "t-atte"}


@dataclass
class Tables:
    metric: str
    preset: str
    #: model -> Unit (Table I), model -> (reg, rnd) (Table II), model -> (ablation, reference) (Table III)
    table1: dict[str, Unit]
    table2: dict[str, tuple[Unit, Unit]]
    table3: dict[str, tuple[Unit, Unit]]
    spacing: str
    regular: str
    odometry: str
    ablation_odometry: str
    bootstrap: Bootstrap
    split: str = "eval"
    in_sample: bool = False

    def cell(self, unit: Unit) -> Estimate:
        return self.bootstrap.estimate(unit)

    def diff(self, a: Unit, b: Unit) -> Estimate:
        return self.bootstrap.difference(a, b)

    @cached_property
    def st_minus_t(self) -> list[tuple[str, str, Estimate]]:
        """(ST model, where: 'trained/tested' spacing, ST minus T paired difference) for every twin pair present."""
        out = []
        for st, t in TWINS.items():
            if st in self.table1 and t in self.table1:
                out.append((st, f"{self.spacing}/{self.spacing}", self.diff(self.table1[st], self.table1[t])))
        for st, t in TWINS.items():
            if st in self.table2 and t in self.table2:
                for k, test in enumerate((self.regular, self.spacing)):
                    out.append((st, f"{self.regular}/{test}", self.diff(self.table2[st][k], self.table2[t][k])))
        return out

    def metrics_json(self) -> dict[str, Any]:
        """The DVC metrics file: every cell and difference (percent) with its interval and seed spread."""
        out: dict[str, Any] = {
            "metric": self.metric,
            "split": self.split,
            "in_sample": self.in_sample,
            "confidence": self.bootstrap.confidence,
            "resamples": self.bootstrap.resamples,
            "images": len(self.bootstrap.images),
            "table1": {},
            "table2": {},
            "table3": {},
            "st_minus_t": {},
        }
        base = self.table1.get("unet")
        for model, unit in self.table1.items():
            out["table1"][model] = {
                **self.cell(unit).to_json(),
                "delta_bl": None if base is None else self.diff(unit, base).to_json(),
            }
        for model, (reg, rnd) in self.table2.items():
            out["table2"][model] = {
                self.regular: self.cell(reg).to_json(),
                self.spacing: self.cell(rnd).to_json(),
                "delta": self.diff(rnd, reg).to_json(),
            }
        for model, (abl, ref) in self.table3.items():
            out["table3"][model] = {
                self.ablation_odometry: self.cell(abl).to_json(),
                self.odometry: self.cell(ref).to_json(),
                "delta": self.diff(ref, abl).to_json(),
            }
        for model, where, est in self.st_minus_t:
            out["st_minus_t"][f"{model}@{where}"] = est.to_json()
        return out


def select(
    units: dict[str, Unit],
    spacing: str,
    regular: str,
    odometry: str,
    ablation_odometry: str,
) -> tuple[dict[str, Unit], dict[str, tuple[Unit, Unit]], dict[str, tuple[Unit, Unit]]]:
    """Fill the tables' cells from the units (the first matching experiment wins)."""

    def find(model: str, train: str, test: str, pose: str | None) -> Unit | None:
        for unit in units.values():
            if (unit.model, unit.train_spacing, unit.test_spacing) == (model, train, test) and unit.odometry == pose:
                return unit
        return None

    def pose_for(model: str, pose: str) -> str | None:
        return pose if is_registered(model) else None

    table1 = {m: u for m in TABLE1_MODELS if (u := find(m, spacing, spacing, pose_for(m, odometry))) is not None}
    table2 = {}
    for m in TABLE2_MODELS:
        reg, rnd = find(m, regular, regular, pose_for(m, odometry)), find(m, regular, spacing, pose_for(m, odometry))
        if reg is not None and rnd is not None:
            table2[m] = (reg, rnd)
    table3 = {}
    for m in TABLE3_MODELS:
        abl, ref = find(m, spacing, spacing, ablation_odometry), find(m, spacing, spacing, odometry)
        if abl is not None and ref is not None:
            table3[m] = (abl, ref)
    return table1, table2, table3


def _fmt(value: float | None) -> str:
    return "–" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.1f}"


def _delta(value: float | None) -> str:
    if value is None or math.isnan(value):
        return "–"
    return f"↑ {value:.1f}" if value > 0 else f"↓ {-value:.1f}" if value < 0 else "0.0"


def fmt_cell(est: Estimate) -> str:
    """``45.3 ± 3.0`` (percent; ± half the 95 % interval)."""
    if math.isnan(est.mean):
        return "–"
    return f"{100 * est.mean:.1f} ± {100 * est.half:.1f}" if not math.isnan(est.half) else f"{100 * est.mean:.1f}"


def fmt_diff(est: Estimate) -> str:
    """``**+2.1 ± 1.5**`` (bold where the interval excludes 0)."""
    if math.isnan(est.mean):
        return "–"
    text = f"{100 * est.mean:+.1f} ± {100 * est.half:.1f}" if not math.isnan(est.half) else f"{100 * est.mean:+.1f}"
    return f"**{text}**" if est.excludes_zero else text


def fmt_sd(est: Estimate) -> str:
    return "–" if math.isnan(est.sd) else f"{100 * est.sd:.1f}"


def title(tables: Tables) -> str:
    label, paper = METRIC_LABEL[tables.metric], PAPER_DATASET[tables.preset]
    head = f"Evaluation: {tables.preset} preset ({label.split()[0]}; the paper's {paper} columns for comparison)"
    if tables.in_sample:
        head += f" — IN-SAMPLE: tested on the {tables.split!r} split the models were trained or validated on"
    return head


def width_text(width: float) -> str:
    """A channel width multiplier as people say it: ``1/16`` for 0.0625, ``1`` for 1.0, ``0.3`` otherwise."""
    if math.isnan(width):
        return "?"
    frac = Fraction(width).limit_denominator(256)
    if frac.numerator == 1 and frac.denominator > 1 and math.isclose(float(frac), width, rel_tol=1e-9):
        return f"1/{frac.denominator}"
    return f"{width:g}"


def budget_text(ev: Evaluation) -> str:
    """The training length asked for (``120-step budget (8.0 epochs of 15 batches)``, ``3-epoch budget (...)``)."""
    steps, epochs, per = (ev.budget.get(k) for k in ("steps", "epochs", "batches_per_epoch"))
    if steps:
        return f"{steps}-step budget" + (f" ({steps / per:.1f} epochs of {per} batches)" if per else "")
    if epochs:
        return f"{epochs}-epoch budget" + (f" ({epochs * per} optimizer steps)" if per else "")
    return f"{ev.steps} optimizer steps" if ev.steps >= 0 else "an unrecorded training length"


def training_note(evaluations: list[Evaluation], preset: str) -> str:
    """What the models are, taken from their model.json (width, input size, budget), beside what the paper trained:
    the reader of a table that puts ours beside the paper's numbers needs both."""
    widths = sorted({width_text(ev.width) for ev in evaluations})
    sizes = sorted({f"{ev.size[0]}x{ev.size[1]}" for ev in evaluations if ev.size is not None})
    budgets = sorted({budget_text(ev) for ev in evaluations})
    ours = f"width-{'/'.join(widths)} networks" + (f" at {'/'.join(sizes)} input" if sizes else "")
    ours += ", " + "; ".join(budgets)
    short = sorted({ev.steps for ev in evaluations if ev.budget.get("steps") and 0 <= ev.steps < ev.budget["steps"]})
    if short:
        ours += f" (stopped early after {'/'.join(str(s) for s in short)} steps)"
    return (
        f"ours: {ours}; the paper: {PAPER_TRAINING[preset]}, up to {PAPER_EPOCHS} epochs. Tiny, briefly trained "
        "models: their scores are not a reproduction of the paper's"
    )


def markdown(tables: Tables, units: dict[str, Unit], notes: list[str]) -> str:
    m, preset = tables.metric, tables.preset
    label, paper = METRIC_LABEL[m], PAPER_DATASET[preset]
    name = label.split()[0]
    boot = tables.bootstrap
    lines = [f"# {title(tables)}", ""]
    where = (
        f"the {tables.split!r} split (IN-SAMPLE: the models saw these frames in training or validation, so the "
        "scores are not held-out scores)"
        if tables.in_sample
        else f"the {tables.split!r} split"
    )
    lines += [
        f"Scores in percent of the data-set-level {name} on {where}: {len(boot.images)} labelled images (class "
        "weights w_c = 1/ln(1.02 + f_c) from each model's training labels). Each cell: mean over seeds ± half of "
        f"its {100 * boot.confidence:.0f} % bootstrap interval over eval images ({boot.resamples} resamples, paired "
        "by image across models); sd: standard deviation over seeds. Differences are paired; **bold**: the "
        "interval excludes 0. Δ_BL: change against the UNet baseline (BL).",
        "",
    ]
    every = [ev for unit in units.values() for ev in unit.evaluations]
    first_table = [ev for unit in tables.table1.values() for ev in unit.evaluations]
    note = training_note(first_table, preset) if first_table else ""
    if every and training_note(every, preset) != note:
        lines += [f"**Ours vs the paper {paper}** (every experiment): {training_note(every, preset)}.", ""]

    lines += [
        f"## Table I: trained and tested on {tables.spacing} spacing",
        "",
    ]
    if note:
        lines += [f"**Ours vs the paper {paper}**: {note}.", ""]
    lines += [
        f"| Model | {label} | sd seeds | seeds | Δ_BL | paper {paper} | paper Δ_BL |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    base = tables.table1.get("unet")
    paper1 = PAPER["table1"][preset]
    for model, unit in tables.table1.items():
        est = tables.cell(unit)
        delta = "-" if base is None or model == "unet" else fmt_diff(tables.diff(unit, base))
        pdelta = "-" if model == "unet" else _delta(paper1[model] - paper1["unet"])
        lines.append(
            f"| {DISPLAY[model]} | {fmt_cell(est)} | {fmt_sd(est)} | {est.seeds} | {delta} | "
            f"{_fmt(paper1[model])} | {pdelta} |"
        )
    if not tables.table1:
        lines.append("| (no trained folder fits this table) | | | | | | |")

    lines += [
        "",
        "## ST minus T (the registration's contribution), paired by image",
        "",
        "| Model | trained / tested on | ST − T | sd seeds |",
        "|---|---|---:|---:|",
    ]
    for model, where_, est in tables.st_minus_t:
        lines.append(f"| {DISPLAY[model]} − {DISPLAY[TWINS[model]]} | {where_} | {fmt_diff(est)} | {fmt_sd(est)} |")
    if not tables.st_minus_t:
        lines.append("| (no ST model with its T twin in the matrix) | | | |")

    lines += [
        "",
        f"## Table II: trained on {tables.regular} spacing, tested on {tables.regular} and {tables.spacing}",
        "",
        f"| Model | {tables.regular} | {tables.spacing} | Δ | paper reg | paper rnd | paper Δ |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for model, (reg, rnd) in tables.table2.items():
        p_reg, p_rnd = PAPER["table2"][preset][model]
        lines.append(
            f"| {DISPLAY[model]} | {fmt_cell(tables.cell(reg))} | {fmt_cell(tables.cell(rnd))} | "
            f"{fmt_diff(tables.diff(rnd, reg))} | {_fmt(p_reg)} | {_fmt(p_rnd)} | {_delta(p_rnd - p_reg)} |"
        )
    if not tables.table2:
        lines.append("| (no trained folder fits this table) | | | | | | |")

    lines += [
        "",
        f"## Table III: ST models with {tables.ablation_odometry} vs {tables.odometry} odometry "
        f"({tables.spacing} spacing)",
        "",
        f"| Model | {tables.ablation_odometry} | {tables.odometry} | Δ | paper wheel | paper RGB-D | paper Δ |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for model, (abl, ref) in tables.table3.items():
        p_w, p_r = PAPER["table3"][preset][model]
        lines.append(
            f"| {DISPLAY[model]} | {fmt_cell(tables.cell(abl))} | {fmt_cell(tables.cell(ref))} | "
            f"{fmt_diff(tables.diff(ref, abl))} | {_fmt(p_w)} | {_fmt(p_r)} | {_delta(p_r - p_w)} |"
        )
    if not tables.table3:
        lines.append("| (no trained folder fits this table) | | | | | | |")

    first = next(iter(units.values()), None)
    classes = first.classes if first is not None else []
    lines += [
        "",
        "## Per-class IoU of every experiment (mean over seeds)",
        "",
        "| Experiment | trained on | tested on | odometry | seeds | images | steps | "
        + " | ".join(f"IoU {c}" for c in classes)
        + " | mIoU | wIoU |",
        "|---|---|---|---|---:|---:|---:|" + "---:|" * (len(classes) + 2),
    ]
    for unit in units.values():
        steps = sorted({ev.steps for ev in unit.evaluations})
        lines.append(
            f"| {unit.name} | {unit.train_spacing} | {unit.test_spacing} | {unit.odometry or '-'} | "
            f"{','.join(str(s) for s in unit.seeds)} | {len(set(unit.evaluations[0].images))} | "
            f"{'/'.join(str(s) for s in steps)} | "
            + " | ".join(_fmt(100 * v) for v in unit.iou)
            + f" | {_fmt(100 * unit.miou)} | {_fmt(100 * unit.wiou)} |"
        )
    noisy = [
        f"{unit.name} (sd {100 * tables.cell(unit).sd:.1f} vs ± {100 * tables.cell(unit).half:.1f})"
        for unit in units.values()
        if tables.cell(unit).sd > tables.cell(unit).half
    ]
    if noisy:
        notes = [
            *notes,
            "the spread over seeds exceeds the interval over eval images for "
            + ", ".join(noisy)
            + ": training randomness, which the intervals do not cover, dominates; a difference marked bold is "
            "then established for these trainings, not for the training procedure (more seeds would tell)",
        ]
    if notes:
        lines += ["", "## Notes", "", *(f"- {n}" for n in notes)]
    return "\n".join(lines) + "\n"
