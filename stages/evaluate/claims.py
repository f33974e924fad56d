"""The paper's claims, each with a verdict from the tables: reproduced, not reproduced, or inconclusive at this budget.

Smitt et al. 2022 make four claims (§V, Tables I-III); each is split into the effects it states per data set (field
is our SB20 stand-in, glasshouse our BUP20 one):

1. temporal models beat the still-image baseline on SB20 (T-GRU +2.9, T-Atte +4.2 wIoU), not on BUP20 (-0.1, -0.7);
2. ST beats T: clearly on BUP20 (GRU +2.5, Atte +3.3 mIoU), mixed on SB20 (GRU -0.9, Atte +0.5); ST-Atte is the best
   model on both;
3. under a frame-rate mismatch (trained regular, tested random) T models lose 1.7-3.9 points and ST models at most
   1.0 (Table II), so ST loses less than T;
4. better odometry gives better ST models: RGB-D (refined) over wheel +0.3 to +2.7 (Table III).

Every effect is an :class:`~models.trained.scoring.Estimate` from the tables' two-level bootstrap (seeds x eval
blocks, paired), and its verdict follows a rule fixed here, before any result is seen, and printed beside it:

- a *gain* (the paper's effect is > 0): reproduced when the interval lies above 0; not reproduced when it lies below
  0; inconclusive otherwise;
- *no gain* (the paper's effect is about 0 or negative: T vs UNet on BUP20): reproduced when the interval lies below
  +``margin`` points (a gain worth the name is ruled out); not reproduced when it lies above 0;
- *mixed* (small effects of either sign: ST - T on SB20): reproduced when the interval lies within ±2 ``margin``;
  not reproduced when it excludes 0 by more than that (a clear effect);
- a *loss* (T models under the mismatch): reproduced when the interval lies below 0; not reproduced when it lies
  above -``margin`` (a loss of more than ``margin`` points is ruled out);
- *at most a loss of x* (ST models under the mismatch): reproduced when the interval lies above -x; not reproduced
  when it lies below -x;
- *the best*: ST-Atte minus the best other model of Table I, a gain.

No verdict but "inconclusive" is given when the data cannot decide (fewer than 3 seeds, 2 eval recordings or 30
labelled images) or when a training it rests on did not converge (``models.trained.convergence``); a claim whose
experiments are missing keeps its row, naming the experiments and how to train them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from models.trained import DISPLAY
from models.trained.convergence import RULE as CONVERGENCE_RULE
from models.trained.scoring import Estimate, Unit
from stages.evaluate.tables import (
    METRIC_LABEL,
    PAPER,
    PAPER_DATASET,
    TABLE1_MODELS,
    TWINS,
    Tables,
    experiment_name,
)

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE, MISSING = "reproduced", "not reproduced", "inconclusive", "missing"


@dataclass(frozen=True)
class Effect:
    """One effect of one claim on one preset: what the paper found and what we measured."""

    claim: int
    what: str
    kind: str
    paper: float | None
    estimate: Estimate | None
    missing: list[str] = field(default_factory=list)
    threshold: float = 0.0
    #: the table cells the effect is computed from (their trainings' convergence decides whether it can be decided)
    cells: tuple[Unit, ...] = field(default=(), compare=False, repr=False)

    @property
    def unconverged(self) -> list[str]:
        """``experiment (seed ...)`` of each cell with a training that did not converge or has no verdict."""
        out: list[str] = []
        for unit in self.cells:
            seeds = unit.unconverged_seeds
            text = f"{unit.name} (seed {', '.join(map(str, seeds))})"
            if seeds and text not in out:
                out.append(text)
        return out

    @property
    def rule(self) -> str:
        t = f"{self.threshold:g}"
        return {
            "gain": "reproduced if the interval > 0, not if < 0",
            "no_gain": f"reproduced if the interval < +{t}, not if > 0",
            "mixed": f"reproduced if the interval within ±{t}, not if it excludes 0 beyond ±{t}",
            "loss": f"reproduced if the interval < 0, not if > -{t}",
            "at_most": f"reproduced if the interval > -{t}, not if < -{t}",
        }[self.kind]

    @property
    def verdict(self) -> str:
        est = self.estimate
        if est is None:
            return MISSING
        if self.unconverged or not est.decidable or math.isnan(est.lo):
            return INCONCLUSIVE
        lo, hi, t = 100 * est.lo, 100 * est.hi, self.threshold
        yes, no = {
            "gain": (lo > 0, hi < 0),
            "no_gain": (hi < t, lo > 0),
            "mixed": (-t < lo and hi < t, lo > t or hi < -t),
            "loss": (hi < 0, lo > -t),
            "at_most": (lo > -t, hi < -t),
        }[self.kind]
        return REPRODUCED if yes else NOT_REPRODUCED if no else INCONCLUSIVE

    def to_json(self) -> dict[str, Any]:
        return {
            "claim": self.claim,
            "effect": self.what,
            "kind": self.kind,
            "rule": self.rule,
            "paper": None if self.paper is None else round(self.paper, 2),
            "ours": None if self.estimate is None else self.estimate.to_json(),
            "verdict": self.verdict,
            "missing": self.missing,
            "unconverged": self.unconverged,
        }


def _paper1(preset: str, a: str, b: str) -> float:
    table = PAPER["table1"][preset]
    return float(table[a] - table[b])


def _paper2(preset: str, model: str) -> float:
    reg, rnd = PAPER["table2"][preset][model]
    return float(rnd - reg)


def _paper3(preset: str, model: str) -> float:
    wheel, rgbd = PAPER["table3"][preset][model]
    return float(rgbd - wheel)


def effects(tables: Tables, margin: float = 1.0) -> list[Effect]:
    """Every effect of the four claims on this preset, measured from ``tables`` (percentage points); an effect with
    a training that did not converge gets no verdict but inconclusive (it describes early training)."""
    preset, t1, t2, t3 = tables.preset, tables.table1, tables.table2, tables.table3
    boot = tables.bootstrap
    sp, reg, odo, abl = tables.spacing, tables.regular, tables.odometry, tables.ablation_odometry
    field_like = preset == "field"
    out: list[Effect] = []

    def need1(*models: str) -> list[str]:
        return [experiment_name(m, sp, odo) for m in models if m not in t1]

    def need2(*models: str) -> list[str]:
        return [experiment_name(m, reg, odo) for m in models if m not in t2]

    # claim 1: T vs the still-image baseline
    for t in ("t-gru", "t-atte"):
        missing = need1(t, "unet")
        est = None if missing else boot.difference(t1[t], t1["unet"])
        kind = "gain" if field_like else "no_gain"
        cells: tuple[Unit, ...] = () if missing else (t1[t], t1["unet"])
        out.append(Effect(1, f"{DISPLAY[t]} − UNet", kind, _paper1(preset, t, "unet"), est, missing, margin, cells))
    # claim 2: ST vs T, and ST-Atte the best model
    for st, t in TWINS.items():
        missing = need1(st, t)
        est = None if missing else boot.difference(t1[st], t1[t])
        kind = "mixed" if field_like else "gain"
        threshold = 2 * margin if field_like else 0.0
        cells = () if missing else (t1[st], t1[t])
        effect = Effect(
            2, f"{DISPLAY[st]} − {DISPLAY[t]}", kind, _paper1(preset, st, t), est, missing, threshold, cells
        )
        out.append(effect)
    missing = need1(*TABLE1_MODELS)
    best_est, best_what, best_paper = (
        None,
        f"ST-Atte − best other ({', '.join(DISPLAY[m] for m in TABLE1_MODELS)})",
        None,
    )
    if not missing:
        others = [m for m in TABLE1_MODELS if m != "st-atte"]
        rival = max(others, key=lambda m: boot.estimate(t1[m]).mean)
        best_est = boot.difference(t1["st-atte"], t1[rival])
        best_what = f"ST-Atte − {DISPLAY[rival]} (the best other model here)"
        paper_rival = max(others, key=lambda m: PAPER["table1"][preset][m])
        best_paper = _paper1(preset, "st-atte", paper_rival)
    out.append(
        Effect(2, best_what, "gain", best_paper, best_est, missing, cells=tuple(t1.values()) if not missing else ())
    )
    # claim 3: frame-rate mismatch (trained regular, tested random minus tested regular)
    for t in ("t-gru", "t-atte"):
        missing = need2(t)
        est = None if missing else boot.difference(t2[t][1], t2[t][0])
        cells = () if missing else tuple(t2[t])
        out.append(
            Effect(3, f"{DISPLAY[t]}: {sp} − {reg} test", "loss", _paper2(preset, t), est, missing, margin, cells)
        )
    for st in TWINS:
        missing = need2(st)
        est = None if missing else boot.difference(t2[st][1], t2[st][0])
        cells = () if missing else tuple(t2[st])
        out.append(
            Effect(3, f"{DISPLAY[st]}: {sp} − {reg} test", "at_most", _paper2(preset, st), est, missing, 1.0, cells)
        )
    for st, t in TWINS.items():
        missing = need2(st, t)
        est = None
        if not missing:
            est = boot.combination(
                {
                    "st_rnd": (t2[st][1], 1.0),
                    "st_reg": (t2[st][0], -1.0),
                    "t_rnd": (t2[t][1], -1.0),
                    "t_reg": (t2[t][0], 1.0),
                }
            )
        paper = _paper2(preset, st) - _paper2(preset, t)
        cells = () if missing else (*t2[st], *t2[t])
        out.append(Effect(3, f"{DISPLAY[st]} loss − {DISPLAY[t]} loss", "gain", paper, est, missing, cells=cells))
    # claim 4: better odometry
    for st in TWINS:
        missing = [] if st in t3 else tables.missing("table3").get(st, [])
        est = None if missing else boot.difference(t3[st][1], t3[st][0])
        cells = () if missing else tuple(t3[st])
        out.append(
            Effect(4, f"{DISPLAY[st]}: {odo} − {abl} odometry", "gain", _paper3(preset, st), est, missing, cells=cells)
        )
    return out


CLAIM_TEXT = {
    1: "temporal models beat the still-image baseline on SB20, not on BUP20",
    2: "ST beats T (clearly on BUP20, mixed on SB20); ST-Atte is the best model",
    3: "under a frame-rate mismatch T models lose 1.7-3.9 points, ST models at most 1.0",
    4: "better odometry (RGB-D over wheel) gives better ST models",
}


@dataclass(frozen=True)
class Provenance:
    """Where the claims table comes from: the profile it was meant to be, and whether the run is that profile."""

    profile: str | None = None
    registered: bool | None = None
    differences: list[str] = field(default_factory=list)
    sha256: str | None = None

    def line(self) -> str:
        if self.profile is None:
            return "Run profile: not a registered profile (no evaluate.profile set)."
        if self.registered:
            return f"Run profile: the registered profile {self.profile} (sha256 {self.sha256})."
        shown = "; ".join(self.differences[:8]) + (" ..." if len(self.differences) > 8 else "")
        return f"Run profile: **not the registered profile** {self.profile}: {shown}."

    def to_json(self) -> dict[str, Any]:
        return {
            "profile": self.profile,
            "registered": self.registered,
            "differences": self.differences,
            "sha256": self.sha256,
        }


def _fmt(est: Estimate | None) -> str:
    if est is None or math.isnan(est.mean):
        return "–"
    if math.isnan(est.lo):
        return f"{100 * est.mean:+.1f}"
    return f"{100 * est.mean:+.1f} [{100 * est.lo:+.1f}, {100 * est.hi:+.1f}]"


def markdown(tables: Tables, found: list[Effect], provenance: Provenance, train_hint: str) -> str:
    """``claims.md``: one row per effect with the paper's number, ours with its interval, the rule and the verdict."""
    paper = PAPER_DATASET[tables.preset]
    seeds = max((len(u.evaluations) for u in tables.table1.values()), default=0)
    reason = tables.bootstrap.undecidable_reason(seeds)
    lines = [
        f"# The paper's claims on the {tables.preset} preset (against the paper's {paper})",
        "",
        provenance.line(),
        "",
        f"Ours: mean over {seeds} seed(s) with the {100 * tables.bootstrap.confidence:.0f} % two-level interval "
        f"(seeds x eval blocks, paired; {len(tables.bootstrap.images)} labelled eval images in "
        f"{tables.bootstrap.recordings} recording(s)), in points of {METRIC_LABEL[tables.metric].split()[0]}. The "
        "rules are fixed in "
        "stages/evaluate/claims.py before any result is seen.",
        "",
    ]
    if reason:
        lines += [f"**No claim can be decided at this budget**: {reason}; every verdict is at most inconclusive.", ""]
    lines += ["| claim | effect | paper | ours [interval] | rule | verdict |", "|---|---|---:|---:|---|---|"]
    for e in found:
        verdict = e.verdict
        if verdict == MISSING:
            verdict = f"missing: {', '.join(e.missing)}"
        elif e.unconverged:
            verdict = f"{verdict}: not converged: {', '.join(e.unconverged)}"
        paper_v = "–" if e.paper is None else f"{e.paper:+.1f}"
        lines.append(f"| {e.claim} | {e.what} | {paper_v} | {_fmt(e.estimate)} | {e.rule} | {verdict} |")
    unconverged = sorted({u for e in found for u in e.unconverged})
    if unconverged:
        lines += [
            "",
            f"**Trainings that did not converge** ({CONVERGENCE_RULE}): {', '.join(unconverged)}. No claim is decided "
            "from them: their effects are inconclusive whatever their intervals say.",
        ]
    missing = sorted({m for e in found for m in e.missing})
    lines += ["", "Claims:", ""] + [f"{k}. {v}" for k, v in CLAIM_TEXT.items()]
    if missing:
        lines += ["", f"To fill the missing rows, train {', '.join(missing)} ({train_hint}) and re-run evaluate."]
    return "\n".join(lines) + "\n"


def to_json(tables: Tables, found: list[Effect], provenance: Provenance) -> dict[str, Any]:
    seeds = max((len(u.evaluations) for u in tables.table1.values()), default=0)
    return {
        "preset": tables.preset,
        "paper_dataset": PAPER_DATASET[tables.preset],
        "metric": tables.metric,
        "seeds": seeds,
        "images": len(tables.bootstrap.images),
        "recordings": tables.bootstrap.recordings,
        "not_decidable_because": tables.bootstrap.undecidable_reason(seeds),
        "provenance": provenance.to_json(),
        "claims": CLAIM_TEXT,
        "effects": [e.to_json() for e in found],
    }
