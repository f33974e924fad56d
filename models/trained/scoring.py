"""Scores of trained models and their uncertainty: the shared scoring core of evaluate, predict and the study.

Scores come from data-set-level confusion matrices ``M[gt, pred]`` (paper §IV-D): IoU per class, mIoU and wIoU with
the loss weights. Nothing here reads files; the stages hand in per-sample confusion matrices.

Two things vary between one published number and the next, and an interval has to cover both:

- **training randomness** (initialisation, sample order): one training per seed; the seeds are the top level;
- **the choice of eval frames**: neighbouring labelled frames of one recording overlap by 80-94 %, so images are
  not independent; the unit of the eval-side resampling is a *block* of consecutive labelled frames (a whole
  recording by default).

:class:`SeedBlockBootstrap` is the two-level interval. Its two levels are *crossed*, not nested: every seed is
tested on the same eval blocks, so the eval-set uncertainty does not shrink as seeds are added (a nested draw,
fresh blocks within each drawn seed, would divide it by the number of seeds). The variance of a cell (the mean over
seeds of the data-set-level score) is estimated as the sum of

- ``v_seed``: the variance over seeds of the per-seed score (on all eval blocks) over the number of seeds, and
- ``v_block``: the variance of the mean-over-seeds score under resampled blocks (one draw of blocks shared by every
  seed and every model: that is what makes differences paired), corrected by ``G / (G - 1)``.

The interval is ``mean ± t(df) sqrt(v_seed + v_block)`` with Welch-Satterthwaite degrees of freedom from ``S - 1``
and ``G - 1``: with 3-5 seeds and 4-8 eval recordings a percentile interval of resampled seeds and blocks is far too
narrow (it uses normal quantiles and the biased ``(S - 1) / S`` bootstrap variance). Measured on synthetic tables
with a known truth (``benchmarks/bench_intervals.py``, 400 draws; 3-8 seeds, 4-8 recordings): the percentile interval
of crossed seed x block resamples covers 59-74 % of the time at a nominal 95 %, this one 95-96 % (cells) and 93-96 %
(paired differences); ``tests/test_scoring.py`` asserts 90-99 %.
Differences and other linear combinations of cells (ST - T, the loss of a T model against that of its ST twin) are
computed per seed index and per block draw, so they are paired by seed and by block.

A difference is *decidable* only with at least :data:`MIN_SEEDS` seeds, :data:`MIN_BLOCKS` eval blocks and
:data:`MIN_IMAGES` labelled eval images; a table marks a difference only when it is decidable and its interval
excludes 0.

:class:`ImageBootstrap` is the older, single-level paired percentile bootstrap over images, kept for comparisons of
one trained model against itself (predict's streaming vs sequence mode), where no training randomness enters.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from scipy import stats

from models.metrics import iou_per_class
from models.trained.errors import ScoringError

#: The paper's metric per preset (§IV-D): wIoU for SB20 (field), mIoU for BUP20 (glasshouse).
METRIC = {"field": "wiou", "glasshouse": "miou"}

#: Fewest seeds, eval blocks and labelled eval images with which a difference can be decided.
MIN_SEEDS = 3
MIN_BLOCKS = 2
MIN_IMAGES = 30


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
    """``[resamples, n]``: how often each of ``n`` units is drawn in each bootstrap resample. One such draw set
    shared by every model makes the bootstrap paired."""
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


def _pct(value: float | None) -> float | None:
    return None if value is None or math.isnan(value) else round(100.0 * value, 2)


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
    #: the training's convergence verdict (model.json ``convergence``; None: trained before the rule existed)
    converged: bool | None = None
    #: how the network departs from the paper's (model.json ``deviations``)
    deviations: list[str] = field(default_factory=list)

    @classmethod
    def of_trained(
        cls,
        name: str,
        meta: Mapping[str, Any],
        test_spacing: str,
        sample_matrices: np.ndarray,
        images: list[tuple[str, int]],
        seed: int,
        odometry: str | None = None,
    ) -> Evaluation:
        """The evaluation of the trained folder whose model.json is ``meta`` (model, classes, weights, budget)."""
        return cls(
            name=name,
            model=str(meta["model"]),
            train_spacing=str(meta["spacing"]),
            test_spacing=test_spacing,
            odometry=odometry,
            classes=list(meta["classes"]),
            weights=[float(w) for w in meta["class_weights"]],
            sample_matrices=sample_matrices,
            images=images,
            seed=seed,
            best_epoch=int(meta["best"]["epoch"]),
            steps=int(meta.get("steps", -1)),
            width=float(meta.get("width", float("nan"))),
            size=(int(meta["size"][0]), int(meta["size"][1])) if meta.get("size") else None,
            budget=dict(meta.get("budget") or {}),
            converged=None
            if not isinstance(meta.get("convergence"), Mapping)
            else bool(meta["convergence"]["converged"]),
            deviations=[str(d) for d in meta.get("deviations") or []],
        )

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


@dataclass
class Unit:
    """One experiment tested on one spacing mode: its evaluations, one per seed (sorted by seed)."""

    evaluations: list[Evaluation]

    def __post_init__(self) -> None:
        assert self.evaluations
        self.evaluations = sorted(self.evaluations, key=lambda ev: ev.seed)
        first = self.evaluations[0]
        self.name, self.model, self.train_spacing = first.name, first.model, first.train_spacing
        self.test_spacing, self.odometry, self.classes = first.test_spacing, first.odometry, first.classes

    @property
    def key(self) -> str:
        return f"{self.name}@{self.test_spacing}"

    @property
    def seeds(self) -> list[int]:
        return [ev.seed for ev in self.evaluations]

    @property
    def unconverged_seeds(self) -> list[int]:
        """Seeds whose training did not converge by the rule (models.trained.convergence), or has no verdict."""
        return [ev.seed for ev in self.evaluations if ev.converged is not True]

    @property
    def convergence_text(self) -> str:
        """ "yes" when every seed converged, else which did not (or have no verdict)."""
        missing = [ev.seed for ev in self.evaluations if ev.converged is None]
        rising = [ev.seed for ev in self.evaluations if ev.converged is False]
        if not missing and not rising:
            return "yes"
        parts = ([f"no (seed {', '.join(map(str, rising))})"] if rising else []) + (
            [f"unknown (seed {', '.join(map(str, missing))})"] if missing else []
        )
        return "; ".join(parts)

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
    """A cell or a difference (fractions): mean over seeds, its interval, the spread over seeds.

    ``v_seed`` / ``v_block`` are the variance components of :class:`SeedBlockBootstrap` (NaN for the image-only
    bootstrap), ``df`` the degrees of freedom of its t quantile, ``decidable`` whether the data are enough to mark a
    difference at all, and ``reason`` why not.
    """

    mean: float
    lo: float
    hi: float
    sd: float
    seeds: int
    v_seed: float = float("nan")
    v_block: float = float("nan")
    df: float = float("nan")
    decidable: bool = True
    reason: str = ""

    @property
    def half(self) -> float:
        return (self.hi - self.lo) / 2

    @property
    def excludes_zero(self) -> bool:
        return bool(self.lo > 0 or self.hi < 0)

    @property
    def marked(self) -> bool:
        """Decidable and the interval excludes 0: the only differences a table marks."""
        return self.decidable and self.excludes_zero

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "mean": _pct(self.mean),
            "lo": _pct(self.lo),
            "hi": _pct(self.hi),
            "sd_seeds": _pct(self.sd),
            "seeds": self.seeds,
            "excludes_0": self.excludes_zero,
            "decidable": self.decidable,
        }
        if not math.isnan(self.df):
            out["df"] = round(self.df, 2)
            out["sd_from_seeds"] = _pct(math.sqrt(self.v_seed)) if self.v_seed >= 0 else None
            out["sd_from_blocks"] = _pct(math.sqrt(self.v_block)) if self.v_block >= 0 else None
        if self.reason:
            out["not_decidable_because"] = self.reason
        return out


def image_blocks(images: Sequence[tuple[str, int]], block_frames: int | None) -> np.ndarray:
    """Block id of every image: its recording (``block_frames`` None), or runs of ``block_frames`` consecutive
    labelled frames within a recording (images sorted by recording and frame first)."""
    order = sorted(range(len(images)), key=lambda k: images[k])
    out = np.zeros(len(images), np.int64)
    block, previous, run = -1, None, 0
    for k in order:
        recording = images[k][0]
        if recording != previous or (block_frames is not None and run >= block_frames):
            block, run = block + 1, 0
        previous = recording
        out[k] = block
        run += 1
    return out


class SeedBlockBootstrap:
    """Two-level (seeds x eval blocks, crossed) paired interval of every cell and difference; see the module doc.

    ``images`` is the common list of eval images (recording, labelled frame); ``block_frames`` None makes every
    recording one block.
    """

    def __init__(
        self,
        images: list[tuple[str, int]],
        resamples: int,
        seed: int,
        confidence: float,
        metric: str,
        block_frames: int | None = None,
    ):
        self.images = images
        self.index = {im: k for k, im in enumerate(images)}
        self.metric = metric
        self.confidence = confidence
        self.resamples = resamples
        self.block_frames = block_frames
        self.block_of = image_blocks(images, block_frames)
        self.blocks = int(self.block_of.max()) + 1 if len(images) else 0
        self.recordings = len({r for r, _ in images})
        rng = np.random.default_rng(np.random.SeedSequence([seed, len(images), self.blocks]))
        #: [R, G]: how often each block is in each resample (one draw set shared by every seed and model)
        self.weights = resample_counts(self.blocks, resamples, rng)
        self._cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    # -- what can be decided ----------------------------------------------------------------------------------

    def undecidable_reason(self, seeds: int) -> str:
        """Why no difference can be decided with ``seeds`` seeds on these images ('' when it can)."""
        reasons = []
        if seeds < MIN_SEEDS:
            reasons.append(
                f"{seeds} seed{'s' if seeds != 1 else ''} (at least {MIN_SEEDS} are needed to measure training "
                "randomness)"
            )
        if self.recordings < MIN_BLOCKS or self.blocks < MIN_BLOCKS:
            reasons.append(f"{self.recordings} eval recording(s) (at least {MIN_BLOCKS})")
        if len(self.images) < MIN_IMAGES:
            reasons.append(f"{len(self.images)} labelled eval images (at least {MIN_IMAGES})")
        return "; ".join(reasons)

    # -- per-unit pieces ---------------------------------------------------------------------------------------

    def image_matrices(self, ev: Evaluation) -> np.ndarray:
        """[n images, K, K]: the samples of each image summed (random spacing may draw several per image)."""
        k = ev.sample_matrices.shape[-1]
        out = np.zeros((len(self.images), k, k), np.int64)
        rows = np.array([self.index[im] for im in ev.images], dtype=np.int64)
        if len(rows):
            np.add.at(out, rows, ev.sample_matrices)
        return out

    def _pieces(self, unit: Unit) -> tuple[np.ndarray, np.ndarray]:
        """``(per-seed full scores [S], per-seed resampled scores [S, R])`` of a unit, in its seed order."""
        if unit.key not in self._cache:
            full, resampled = [], []
            for ev in unit.evaluations:
                m = self.image_matrices(ev)
                k = m.shape[-1]
                per_block = np.zeros((self.blocks, k, k), np.float64)
                np.add.at(per_block, self.block_of, m.astype(np.float64))
                full.append(float(scores(per_block.sum(0), ev.weights, self.metric)))
                drawn = np.einsum("rg,gij->rij", self.weights, per_block)
                resampled.append(scores(drawn, ev.weights, self.metric))
            self._cache[unit.key] = (np.array(full), np.stack(resampled))
        return self._cache[unit.key]

    @staticmethod
    def shared_seeds(units: Sequence[Unit]) -> list[int]:
        """The seeds every unit holds (a comparison pairs by seed, so it uses only these)."""
        common = set(units[0].seeds)
        for u in units[1:]:
            common &= set(u.seeds)
        return sorted(common)

    # -- estimates ---------------------------------------------------------------------------------------------

    def combination(self, terms: Mapping[str, tuple[Unit, float]]) -> Estimate:
        """``Σ coef * unit`` (e.g. ``{a: (A, 1), b: (B, -1)}`` for A - B), paired by seed and by block draw.

        Units trained with different seed lists are compared on the seeds they share (the estimate's ``seeds``
        says how many); units that share no seed cannot be paired and are refused, naming them.
        """
        units = [u for u, _ in terms.values()]
        seeds = self.shared_seeds(units)
        if not seeds:
            raise ScoringError(
                "the experiments compared share no training seed: "
                + "; ".join(f"{u.name} seeds {u.seeds}" for u in units)
                + ". Differences are paired by seed, so they need common seeds: train the same seeds for both "
                "(params train.seeds / train.ablation_seeds, `dvc repro`)."
            )
        per_seed = np.zeros(len(seeds))
        replicates = np.zeros((len(seeds), self.resamples))
        for unit, coef in terms.values():
            full, resampled = self._pieces(unit)
            rows = [unit.seeds.index(s) for s in seeds]
            per_seed = per_seed + coef * full[rows]
            replicates = replicates + coef * resampled[rows]
        with np.errstate(invalid="ignore"):
            mean_replicates = np.nanmean(replicates, 0) if len(seeds) else np.zeros(0)
        return self._estimate(per_seed, mean_replicates)

    def estimate(self, unit: Unit) -> Estimate:
        return self.combination({"a": (unit, 1.0)})

    def difference(self, a: Unit, b: Unit) -> Estimate:
        """``a - b``, paired by seed and by eval block."""
        if a.key == b.key:  # exactly 0, whatever the data could decide
            reason = self.undecidable_reason(len(a.seeds))
            return Estimate(0.0, 0.0, 0.0, 0.0, len(a.seeds), 0.0, 0.0, float("nan"), not reason, reason)
        return self.combination({"a": (a, 1.0), "b": (b, -1.0)})

    def _estimate(self, per_seed: np.ndarray, replicates: np.ndarray) -> Estimate:
        s, g = len(per_seed), self.blocks
        mean = float(np.mean(per_seed)) if s else float("nan")
        sd = float(np.std(per_seed, ddof=1)) if s > 1 else float("nan")
        finite = replicates[np.isfinite(replicates)]
        v_block = float(np.var(finite, ddof=1)) * g / (g - 1) if g > 1 and len(finite) > 1 else float("nan")
        v_seed = sd**2 / s if s > 1 else float("nan")
        parts = [(v, n - 1) for v, n in ((v_seed, s), (v_block, g)) if not math.isnan(v) and n > 1]
        total = sum(v for v, _ in parts)
        if not parts or math.isnan(mean):
            lo = hi = df = float("nan")
        elif total <= 0:
            lo = hi = mean
            df = float(sum(d for _, d in parts))
        else:
            df = total**2 / sum(v**2 / d for v, d in parts if v > 0)
            half = float(stats.t.ppf((1 + self.confidence) / 2, df)) * math.sqrt(total)
            lo, hi = mean - half, mean + half
        reason = self.undecidable_reason(s)
        return Estimate(mean, lo, hi, sd, s, v_seed, v_block, df, decidable=not reason, reason=reason)


class ImageBootstrap:
    """Paired percentile bootstrap over eval images for units of *one* trained model each (no training
    randomness enters): one set of resampled image indices for every unit."""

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

    def estimate(self, unit: Unit) -> Estimate:
        point, dist = self.distribution(unit)
        lo, hi = percentile_interval(dist, self.confidence)
        return Estimate(point, lo, hi, unit.spread(self.metric), len(unit.evaluations))

    def difference(self, a: Unit, b: Unit) -> Estimate:
        """``a - b``, paired by image (the same resamples)."""
        pa, da = self.distribution(a)
        pb, db = self.distribution(b)
        lo, hi = percentile_interval(da - db, self.confidence)
        return Estimate(pa - pb, lo, hi, float("nan"), min(len(a.evaluations), len(b.evaluations)))
