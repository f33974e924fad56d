"""The registration test's report: registration.md (one table per ST experiment), registration.json, and
registration.png (score against registration error, the T and UNet models as flat bands)."""

from __future__ import annotations

import json
import math
import textwrap
from typing import TYPE_CHECKING, Any

from data_schema.storage.atomic import atomic_directory
from data_schema.store import software_version
from models.trained import DISPLAY

if TYPE_CHECKING:
    from models.trained.scoring import Estimate
    from stages.robustness.config import RobustnessConfig
    from stages.robustness.run import RobustnessSummary


def _cell(estimate: Estimate | None, decide: bool) -> str:
    if estimate is None:
        return "-"
    if math.isnan(estimate.lo) or math.isnan(estimate.hi):
        return f"{100 * estimate.mean:+.1f}"
    text = f"{100 * estimate.mean:+.1f} [{100 * estimate.lo:+.1f}, {100 * estimate.hi:+.1f}]"
    return f"**{text}**" if decide and estimate.marked else text


def _score(estimate: Estimate) -> str:
    mean, lo, hi, sd = (100 * value for value in (estimate.mean, estimate.lo, estimate.hi, estimate.sd))
    if math.isnan(lo) or math.isnan(hi):
        return f"{mean:.1f} (no interval: {estimate.seeds} seed)"
    return f"{mean:.1f} [{lo:.1f}, {hi:.1f}] (seed sd {sd:.1f})"


def _px(value: float) -> str:
    return "n/a (no gt)" if math.isnan(value) else f"{value:.2f}"


def markdown(config: RobustnessConfig, summary: RobustnessSummary) -> str:
    decide = not summary.undecidable
    metric = summary.metric
    lines = [
        f"# Registration test ({config.preset}, {metric}, {config.split} split, {config.spacing} spacing)",
        "",
        f"Trained ST models scored with Δ swapped at test time; seeds {config.seeds}; "
        f"{int(config.confidence * 100)} % two-level intervals (seeds x eval recordings). "
        + ("**Bold**: the interval excludes 0." if decide else f"Nothing is marked: {summary.undecidable}."),
        "",
        "Registration error: mean end-point distance of the Δ fed from the ground truth's, in pixels at the network "
        "input; 'lost': share of the ground truth's valid pixels left without Δ.",
        "",
        "Flat lines (no Δ): "
        + "; ".join(
            f"{DISPLAY.get(u.model, u.model)} ({name}) {_score(e)}" for name, (u, e) in summary.baselines.items()
        ),
        "",
    ]
    for experiment in dict.fromkeys(v.experiment for v in summary.variants):
        rows = [v for v in summary.variants if v.experiment == experiment]
        lines += [
            f"## {experiment} (trained with Δ from {rows[0].trained_with})",
            "",
            f"| Δ at test time | error [px] | lost | {metric} | - Δ it was trained with | - its T model |",
            "|---|---|---|---|---|---|",
        ]
        for v in rows:
            assert v.estimate is not None
            lost = "n/a" if math.isnan(v.lost_share) else f"{100 * v.lost_share:.1f} %"
            name = v.delta + (" (as trained)" if v.delta == v.trained_with else "")
            lines.append(
                f"| {name} | {_px(v.error_px)} | {lost} | {_score(v.estimate)} | {_cell(v.versus_trained, decide)} | "
                f"{_cell(v.versus_temporal, decide)} |"
            )
        lines.append("")
    if summary.warnings:
        lines += ["Notes:", "", *[f"- {w}" for w in summary.warnings], ""]
    lines.append(f"croptrail {software_version()}")
    return "\n".join(lines) + "\n"


def as_json(config: RobustnessConfig, summary: RobustnessSummary) -> dict[str, Any]:
    return {
        "preset": config.preset,
        "metric": summary.metric,
        "seeds": config.seeds,
        "split": config.split,
        "spacing": config.spacing,
        "undecidable": summary.undecidable or None,
        "baselines": {name: {"model": u.model, **e.to_json()} for name, (u, e) in summary.baselines.items()},
        "variants": [
            {
                "experiment": v.experiment,
                "delta": v.delta,
                "trained_with": v.trained_with,
                "error_px": None if math.isnan(v.error_px) else v.error_px,
                "lost_share": None if math.isnan(v.lost_share) else v.lost_share,
                "score": v.estimate.to_json() if v.estimate else None,
                "versus_trained": v.versus_trained.to_json() if v.versus_trained else None,
                "versus_temporal": v.versus_temporal.to_json() if v.versus_temporal else None,
            }
            for v in summary.variants
        ],
        "notes": summary.warnings,
        "software": software_version(),
    }


def figure(path: Any, report: dict[str, Any]) -> None:
    """registration.png from registration.json's content (so a figure can be redrawn from a published report):
    top, each Δ's score against its registration error with the T and UNet models as bands; bottom, the paired
    difference ST with that Δ - its T model, where a point above 0 is registration paying off."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = report["variants"]
    experiments = list(dict.fromkeys(v["experiment"] for v in variants))
    fig, axes = plt.subplots(2, len(experiments), figsize=(6.4 * len(experiments), 8.2), squeeze=False, sharex="col")
    controls = {"identity", "shuffled", "plane"}
    for col, experiment in enumerate(experiments):
        rows = [v for v in variants if v["experiment"] == experiment]
        known = [v["error_px"] for v in rows if v["error_px"] is not None]
        right = max(known) * 1.15 + 0.05 if known else 1.0
        top, bottom = axes[0][col], axes[1][col]
        for k, (name, base) in enumerate(report["baselines"].items()):
            colour = f"C{k + 2}"
            if base["lo"] is not None and base["hi"] is not None:  # to_json's figures are percent
                top.axhspan(base["lo"], base["hi"], color=colour, alpha=0.12)
            top.axhline(base["mean"], color=colour, lw=1.2, label=f"{name} (no Δ)")
        bottom.axhline(0.0, color="k", lw=0.8)
        for k, v in enumerate(rows):
            x = v["error_px"] if v["error_px"] is not None else right
            marker = "s" if v["delta"] in controls else "o"
            colour = "C0" if v["delta"] == v["trained_with"] else ("C3" if v["delta"] in controls else "C1")
            for ax, estimate in ((top, v["score"]), (bottom, v["versus_temporal"])):
                if estimate is None:
                    continue
                mean, lo, hi = (estimate[key] for key in ("mean", "lo", "hi"))
                if mean is None:
                    continue
                bars = None if lo is None or hi is None else [[mean - lo], [hi - mean]]  # one seed: no interval
                ax.errorbar([x], [mean], yerr=bars, fmt=marker, color=colour, capsize=3)
                ax.annotate(v["delta"], (x, mean), textcoords="offset points", xytext=(5, 6 if k % 2 else -10),
                            fontsize=7)  # fmt: skip
        top.set_ylabel(f"{report['metric']} [%] ({report['split']})")
        top.set_title(f"{experiment} ({report['preset']})", fontsize=10)
        top.legend(fontsize=7, loc="lower left")
        bottom.set_ylabel("ST with this Δ - its T model [points]")
        bottom.set_xlabel("registration error of the Δ fed [px at the network input, against the gt Δ]")
    seeds = len(report["seeds"])
    title = (
        f"ST models with Δ swapped at test time; circles: pose sources and pose noise, squares: controls; {seeds} "
        "seed(s), 95 % intervals over seeds and eval recordings"
    ) + (" (nothing decidable)" if report["undecidable"] else "")
    fig.suptitle(textwrap.fill(title, 95 * len(experiments)), fontsize=9)  # one panel is narrower than the title
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(config: RobustnessConfig, summary: RobustnessSummary) -> None:
    with atomic_directory(config.out_dir) as folder:
        (folder / "registration.md").write_text(markdown(config, summary))
        report = as_json(config, summary)
        (folder / "registration.json").write_text(json.dumps(report, indent=2) + "\n")
        figure(folder / "registration.png", report)
