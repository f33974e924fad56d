"""The paper's tables from evaluation results: which evaluation fills which cell, and their markdown.

Scores are percentages of the preset's metric (field: wIoU, SB20-like; glasshouse: mIoU, BUP20-like). The
paper's own figures (Smitt et al. 2022, Tables I-III) are printed beside them for comparison: field against
SB20, glasshouse against BUP20.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from models.metrics import iou_per_class, weighted_iou
from stages.train.experiments import DISPLAY, is_registered

#: Row order of the paper's tables.
TABLE1_MODELS = ("unet", "deeplabv3", "t-gru", "st-gru", "t-atte", "st-atte")
TABLE2_MODELS = ("t-gru", "t-atte", "st-gru", "st-atte")
TABLE3_MODELS = ("st-gru", "st-atte")
METRIC = {"field": "wiou", "glasshouse": "miou"}
METRIC_LABEL = {"wiou": "wIoU [%]", "miou": "mIoU [%]"}
PAPER_DATASET = {"field": "SB20", "glasshouse": "BUP20"}
#: The paper's figures: field = SB20 (wIoU), glasshouse = BUP20 (mIoU).
PAPER = {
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
    """One trained folder tested on one spacing mode of the eval split."""

    name: str
    model: str
    train_spacing: str
    test_spacing: str
    odometry: str | None
    classes: list[str]
    weights: list[float]
    matrix: np.ndarray
    per_image: list[float] = field(default_factory=list)
    samples: int = 0
    best_epoch: int = -1

    @property
    def key(self) -> str:
        return f"{self.name}@{self.test_spacing}"

    @property
    def iou(self) -> list[float]:
        return [float(v) for v in iou_per_class(torch.as_tensor(self.matrix))]

    @property
    def miou(self) -> float:
        values = [v for v in self.iou if not math.isnan(v)]
        return float(np.mean(values)) if values else float("nan")

    @property
    def wiou(self) -> float:
        return float(weighted_iou(torch.as_tensor(self.matrix), torch.as_tensor(self.weights)))

    def score(self, metric: str) -> float:
        return self.wiou if metric == "wiou" else self.miou

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name, "model": self.model, "train_spacing": self.train_spacing, "test_spacing": self.test_spacing,
            "odometry": self.odometry, "samples": self.samples, "best_epoch": self.best_epoch,
            "classes": self.classes, "class_weights": self.weights, "confusion_matrix": self.matrix.tolist(),
            "iou": {c: _pct(v) for c, v in zip(self.classes, self.iou)}, "miou": _pct(self.miou), "wiou": _pct(self.wiou),
            "per_image": [_pct(v) for v in self.per_image],
        }


def _pct(value: float) -> float | None:
    return None if math.isnan(value) else round(100.0 * value, 2)


@dataclass
class Tables:
    metric: str
    preset: str
    #: model -> Evaluation (Table I), model -> (reg, rnd) (Table II), model -> (ablation, reference) (Table III)
    table1: dict[str, Evaluation]
    table2: dict[str, tuple[Evaluation, Evaluation]]
    table3: dict[str, tuple[Evaluation, Evaluation]]
    spacing: str
    regular: str
    odometry: str
    ablation_odometry: str

    def metrics_json(self) -> dict[str, Any]:
        """The DVC metrics file: the three tables' scores (percent) and changes."""
        m = self.metric
        out: dict[str, Any] = {"metric": m, "table1": {}, "table2": {}, "table3": {}}
        base = self.table1.get("unet")
        for model, ev in self.table1.items():
            out["table1"][model] = {m: _pct(ev.score(m)), "delta_bl": None if base is None else _pct(ev.score(m) - base.score(m))}
        for model, (reg, rnd) in self.table2.items():
            out["table2"][model] = {self.regular: _pct(reg.score(m)), self.spacing: _pct(rnd.score(m)),
                                    "delta": _pct(rnd.score(m) - reg.score(m))}
        for model, (abl, ref) in self.table3.items():
            out["table3"][model] = {self.ablation_odometry: _pct(abl.score(m)), self.odometry: _pct(ref.score(m)),
                                    "delta": _pct(ref.score(m) - abl.score(m))}
        return out


def select(evaluations: dict[str, Evaluation], spacing: str, regular: str, odometry: str, ablation_odometry: str,
           ) -> tuple[dict[str, Evaluation], dict[str, tuple[Evaluation, Evaluation]], dict[str, tuple[Evaluation, Evaluation]]]:
    """Fill the tables' cells from the evaluations (the first matching folder wins)."""

    def find(model: str, train: str, test: str, pose: str | None) -> Evaluation | None:
        for ev in evaluations.values():
            if (ev.model, ev.train_spacing, ev.test_spacing) == (model, train, test) and ev.odometry == pose:
                return ev
        return None

    def pose_for(model: str, pose: str) -> str | None:
        return pose if is_registered(model) else None

    table1 = {m: ev for m in TABLE1_MODELS if (ev := find(m, spacing, spacing, pose_for(m, odometry))) is not None}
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


def markdown(tables: Tables, evaluations: dict[str, Evaluation], notes: list[str]) -> str:
    m, preset = tables.metric, tables.preset
    label, paper = METRIC_LABEL[m], PAPER_DATASET[preset]
    pct = lambda ev: 100.0 * ev.score(m)  # noqa: E731
    lines = [f"# Evaluation: {preset} preset ({label.split()[0]}; the paper's {paper} columns for comparison)", ""]
    lines += [f"Scores in percent of the data-set-level {label.split()[0]} on the eval split (class weights "
              "w_c = 1/ln(1.02 + f_c) from each model's training labels); Δ_BL: change against the UNet baseline.", ""]

    lines += [f"## Table I: trained and tested on {tables.spacing} spacing", "",
              f"| Model | {label} | Δ_BL | paper {paper} | paper Δ_BL |", "|---|---:|---:|---:|---:|"]
    base = tables.table1.get("unet")
    paper1 = PAPER["table1"][preset]
    for model, ev in tables.table1.items():
        delta = None if base is None or model == "unet" else pct(ev) - pct(base)
        pdelta = None if model == "unet" else paper1[model] - paper1["unet"]
        lines.append(f"| {DISPLAY[model]} | {_fmt(pct(ev))} | {_delta(delta) if model != 'unet' else '-'} | "
                     f"{_fmt(paper1[model])} | {_delta(pdelta) if model != 'unet' else '-'} |")
    if not tables.table1:
        lines.append("| (no trained folder fits this table) | | | | |")

    lines += ["", f"## Table II: trained on {tables.regular} spacing, tested on {tables.regular} and {tables.spacing}", "",
              f"| Model | {tables.regular} | {tables.spacing} | Δ | paper reg | paper rnd | paper Δ |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for model, (reg, rnd) in tables.table2.items():
        p_reg, p_rnd = PAPER["table2"][preset][model]
        lines.append(f"| {DISPLAY[model]} | {_fmt(pct(reg))} | {_fmt(pct(rnd))} | {_delta(pct(rnd) - pct(reg))} | "
                     f"{_fmt(p_reg)} | {_fmt(p_rnd)} | {_delta(p_rnd - p_reg)} |")
    if not tables.table2:
        lines.append("| (no trained folder fits this table) | | | | | | |")

    lines += ["", f"## Table III: ST models with {tables.ablation_odometry} vs {tables.odometry} odometry "
                  f"({tables.spacing} spacing)", "",
              f"| Model | {tables.ablation_odometry} | {tables.odometry} | Δ | paper wheel | paper RGB-D | paper Δ |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for model, (abl, ref) in tables.table3.items():
        p_w, p_r = PAPER["table3"][preset][model]
        lines.append(f"| {DISPLAY[model]} | {_fmt(pct(abl))} | {_fmt(pct(ref))} | {_delta(pct(ref) - pct(abl))} | "
                     f"{_fmt(p_w)} | {_fmt(p_r)} | {_delta(p_r - p_w)} |")
    if not tables.table3:
        lines.append("| (no trained folder fits this table) | | | | | | |")

    classes = next(iter(evaluations.values())).classes if evaluations else []
    lines += ["", "## Per-class IoU of every evaluation", "",
              "| Trained folder | trained on | tested on | odometry | samples | best epoch | "
              + " | ".join(f"IoU {c}" for c in classes) + " | mIoU | wIoU |",
              "|---|---|---|---|---:|---:|" + "---:|" * (len(classes) + 2)]
    for ev in evaluations.values():
        lines.append(f"| {ev.name} | {ev.train_spacing} | {ev.test_spacing} | {ev.odometry or '-'} | {ev.samples} | "
                     f"{ev.best_epoch} | " + " | ".join(_fmt(100 * v) for v in ev.iou)
                     + f" | {_fmt(100 * ev.miou)} | {_fmt(100 * ev.wiou)} |")
    if notes:
        lines += ["", "## Notes", "", *(f"- {n}" for n in notes)]
    return "\n".join(lines) + "\n"
