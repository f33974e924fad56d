"""The paper's tables from evaluation results: which evaluation fills which cell, their statistics and markdown.

Scores are percentages of the preset's metric (field: wIoU, SB20-like; glasshouse: mIoU, BUP20-like). The
paper's own figures (Smitt et al. 2022, Tables I-III) are printed beside them for comparison: field against
SB20, glasshouse against BUP20.

One *evaluation* is one trained folder (one experiment, one seed) tested on one spacing mode; a *unit* is one
experiment on one test spacing, over its seeds. A cell is the unit's mean over seeds of the data-set-level score,
with the spread (standard deviation) over seeds and a 95 % interval that covers both training randomness and the
choice of eval frames (:class:`models.trained.scoring.SeedBlockBootstrap`: seeds x blocks of consecutive labelled
eval frames, whole recordings by default). Differences (against UNet, ST minus T, random minus regular, refined
minus wheel, and the difference of two such differences) are paired by seed and by eval block; a difference is
marked (bold) only when its interval excludes 0 *and* the data can decide at all (at least 3 seeds, 2 eval
recordings and 30 labelled eval images); otherwise the tables say why nothing is marked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from functools import cached_property
from typing import Any

from models.trained import DISPLAY, is_registered
from models.trained.convergence import RULE as CONVERGENCE_RULE
from models.trained.scoring import Estimate, Evaluation, SeedBlockBootstrap, Unit

#: Row order of the paper's tables.
TABLE1_MODELS = ("unet", "deeplabv3", "t-gru", "st-gru", "t-atte", "st-atte")
TABLE2_MODELS = ("t-gru", "t-atte", "st-gru", "st-atte")
TABLE3_MODELS = ("st-gru", "st-atte")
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
    bootstrap: SeedBlockBootstrap
    split: str = "eval"
    in_sample: bool = False

    def cell(self, unit: Unit) -> Estimate:
        return self.bootstrap.estimate(unit)

    def missing(self, table: str) -> dict[str, list[str]]:
        """model -> the experiments that a row of ``table`` (table1/2/3) needs and that were not evaluated."""
        out: dict[str, list[str]] = {}
        if table == "table1":
            for m in TABLE1_MODELS:
                if m not in self.table1:
                    out[m] = [experiment_name(m, self.spacing, self.odometry)]
        elif table == "table2":
            for m in TABLE2_MODELS:
                if m not in self.table2:
                    out[m] = [experiment_name(m, self.regular, self.odometry)]
        else:
            for m in TABLE3_MODELS:
                if m not in self.table3:
                    wanted = [experiment_name(m, self.spacing, o) for o in (self.ablation_odometry, self.odometry)]
                    have = {u.name for u in self.table1.values()}
                    out[m] = [w for w in wanted if w not in have] or wanted
        return out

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
        out["missing"] = {t: self.missing(t) for t in ("table1", "table2", "table3")}
        seeds = max((len(u.evaluations) for u in self.table1.values()), default=0)
        out["decidable"] = not self.bootstrap.undecidable_reason(seeds)
        out["not_decidable_because"] = self.bootstrap.undecidable_reason(seeds)
        out["recordings"] = self.bootstrap.recordings
        out["blocks"] = self.bootstrap.blocks
        return out


def experiment_name(model: str, spacing: str, odometry: str) -> str:
    """The experiment (trained folder) name of a model trained on ``spacing`` (ST models: with ``odometry``)."""
    return f"{model}-{spacing}" + (f"-{odometry}" if is_registered(model) else "")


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
    """``**+2.1 ± 1.5**`` (bold where the data can decide and the interval excludes 0)."""
    if math.isnan(est.mean):
        return "–"
    text = f"{100 * est.mean:+.1f} ± {100 * est.half:.1f}" if not math.isnan(est.half) else f"{100 * est.mean:+.1f}"
    return f"**{text}**" if est.marked else text


def fmt_sd(est: Estimate) -> str:
    return "–" if math.isnan(est.sd) else f"{100 * est.sd:.1f}"


def block_text(boot: SeedBlockBootstrap) -> str:
    """What one block of the eval-side resampling is (``4 blocks: whole recordings``)."""
    what = "whole recordings" if boot.block_frames is None else f"runs of {boot.block_frames} labelled frames"
    return f"{boot.blocks} blocks: {what}"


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
    """The tables page: what a cell means, Tables I-III beside the paper's, ST minus T, per-class IoU, notes."""
    intro, note = _intro(tables, units)
    lines = [
        *intro,
        *_table1(tables, note),
        *_st_minus_t(tables),
        *_table2(tables),
        *_table3(tables),
        *_per_class(units),
        *_notes(units, notes),
    ]
    return "\n".join(lines) + "\n"


def _intro(tables: Tables, units: dict[str, Unit]) -> tuple[list[str], str]:
    """Title, what a cell is, whether any claim can be decided, and the training note (returned for Table I)."""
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
        f"Scores in percent of the data-set-level {name} on {where}: {len(boot.images)} labelled images in "
        f"{boot.recordings} recording(s) (class weights w_c = 1/ln(1.02 + f_c) from each model's training labels). "
        "Each cell: mean over seeds ± half of its "
        f"{100 * boot.confidence:.0f} % interval over seeds and eval blocks ({block_text(boot)}; seeds and blocks "
        "resampled, t quantile with Welch-Satterthwaite degrees of freedom); sd: standard deviation over seeds. "
        "Differences are paired by seed and by block; **bold**: the interval excludes 0 and the data can decide. "
        "Δ_BL: change against the UNet baseline (BL).",
        "",
    ]
    seeds = max((len(u.evaluations) for u in units.values()), default=0)
    reason = boot.undecidable_reason(seeds)
    if reason:
        lines += [
            f"**No claim can be decided from these tables**: {reason}. Nothing is marked; the intervals are shown "
            "for what they are worth.",
            "",
        ]
    every = [ev for unit in units.values() for ev in unit.evaluations]
    first_table = [ev for unit in tables.table1.values() for ev in unit.evaluations]
    note = training_note(first_table, preset) if first_table else ""
    if every and training_note(every, preset) != note:
        lines += [f"**Ours vs the paper {paper}** (every experiment): {training_note(every, preset)}.", ""]
    return lines, note


def _table1(tables: Tables, note: str) -> list[str]:
    preset, label, paper = tables.preset, METRIC_LABEL[tables.metric], PAPER_DATASET[tables.preset]
    lines = [
        f"## Table I: trained and tested on {tables.spacing} spacing",
        "",
    ]
    if note:
        lines += [f"**Ours vs the paper {paper}**: {note}.", ""]
    lines += [
        f"| Model | {label} | sd seeds | seeds | converged | Δ_BL | paper {paper} | paper Δ_BL |",
        "|---|---:|---:|---:|---|---:|---:|---:|",
    ]
    base = tables.table1.get("unet")
    paper1 = PAPER["table1"][preset]
    for model, unit in tables.table1.items():
        est = tables.cell(unit)
        delta = "-" if base is None or model == "unet" else fmt_diff(tables.diff(unit, base))
        pdelta = "-" if model == "unet" else _delta(paper1[model] - paper1["unet"])
        lines.append(
            f"| {DISPLAY[model]} | {fmt_cell(est)} | {fmt_sd(est)} | {est.seeds} | {unit.convergence_text} | {delta} | "
            f"{_fmt(paper1[model])} | {pdelta} |"
        )
    for model, names in tables.missing("table1").items():
        lines.append(f"| {DISPLAY[model]} | not trained: {', '.join(names)} | | | | | {_fmt(paper1[model])} | |")

    return lines


def _st_minus_t(tables: Tables) -> list[str]:
    lines = [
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

    return lines


def _table2(tables: Tables) -> list[str]:
    preset = tables.preset
    lines = [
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
    for model, names in tables.missing("table2").items():
        p_reg, p_rnd = PAPER["table2"][preset][model]
        lines.append(
            f"| {DISPLAY[model]} | not trained: {', '.join(names)} | | | {_fmt(p_reg)} | {_fmt(p_rnd)} | "
            f"{_delta(p_rnd - p_reg)} |"
        )

    return lines


def _table3(tables: Tables) -> list[str]:
    preset = tables.preset
    lines = [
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
    for model, names in tables.missing("table3").items():
        p_w, p_r = PAPER["table3"][preset][model]
        lines.append(
            f"| {DISPLAY[model]} | not trained: {', '.join(names)} | | | {_fmt(p_w)} | {_fmt(p_r)} | "
            f"{_delta(p_r - p_w)} |"
        )

    return lines


def _per_class(units: dict[str, Unit]) -> list[str]:
    lines: list[str] = []
    first = next(iter(units.values()), None)
    classes = first.classes if first is not None else []
    lines += [
        "",
        "## Per-class IoU of every experiment (mean over seeds)",
        "",
        "| Experiment | trained on | tested on | odometry | seeds | images | steps | converged | "
        + " | ".join(f"IoU {c}" for c in classes)
        + " | mIoU | wIoU |",
        "|---|---|---|---|---:|---:|---:|---|" + "---:|" * (len(classes) + 2),
    ]
    for unit in units.values():
        steps = sorted({ev.steps for ev in unit.evaluations})
        lines.append(
            f"| {unit.name} | {unit.train_spacing} | {unit.test_spacing} | {unit.odometry or '-'} | "
            f"{','.join(str(s) for s in unit.seeds)} | {len(set(unit.evaluations[0].images))} | "
            f"{'/'.join(str(s) for s in steps)} | {unit.convergence_text} | "
            + " | ".join(_fmt(100 * v) for v in unit.iou)
            + f" | {_fmt(100 * unit.miou)} | {_fmt(100 * unit.wiou)} |"
        )
    return lines


def _notes(units: dict[str, Unit], notes: list[str]) -> list[str]:
    unconverged = [u.name for u in units.values() if u.unconverged_seeds]
    if unconverged:
        notes = [
            f"Not converged by the rule ({CONVERGENCE_RULE}): {', '.join(sorted(set(unconverged)))}. Their scores "
            "describe a model still learning; claims.md decides nothing from them.",
            *notes,
        ]
    deviations = sorted({d for u in units.values() for ev in u.evaluations for d in ev.deviations})
    notes = [*notes, *(f"Deviation from the paper's network: {d}." for d in deviations)]
    return ["", "## Notes", "", *(f"- {n}" for n in notes)] if notes else []
