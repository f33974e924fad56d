"""The nuisance study's report: nuisances.md (per nuisance: the arms' scores and the differences that answer "does
registration help here, and does training on the nuisance help"), nuisances.json, and nuisances.png."""

from __future__ import annotations

import json
import math
import platform
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING, Any

from data_schema.storage.atomic import atomic_directory
from data_schema.store import software_version

if TYPE_CHECKING:
    from models.trained.scoring import Estimate
    from stages.nuisances.config import NuisancesConfig
    from stages.nuisances.run import NuisancesSummary

#: What each nuisance is, for the report's readers.
WHAT = {
    "shadow": "hard cast shadows of plants and robot body (sunny variant, colour.cast_shadows 1.0), every frame",
    "robot": "a wheel in a bottom corner of every frame (its pixels are unlabelled: the robot mask)",
    "blur": "motion-blur bursts on random frames; affected = pixels smeared across a class boundary",
    "exposure": "exposure jumps of 1-2 stops on random frames; affected = every pixel of the frame",
    "glare": "saturated glare patches on random frames",
}


def commit() -> str | None:
    """The commit of the code that wrote the report (None outside a git checkout); '+dirty' with local changes."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        status = ["git", "status", "--porcelain", "--untracked-files=no"]  # generated reports are not the code
        dirty = subprocess.run(status, cwd=here, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if head.returncode != 0:
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def _score(e: Estimate | None) -> str:
    if e is None or math.isnan(e.mean):
        return "n/a"
    if math.isnan(e.lo) or math.isnan(e.hi):
        return f"{100 * e.mean:.1f}"
    return f"{100 * e.mean:.1f} [{100 * e.lo:.1f}, {100 * e.hi:.1f}]"


def _diff(e: Estimate | None, decide: bool) -> str:
    if e is None or math.isnan(e.mean):
        return "n/a"
    if math.isnan(e.lo) or math.isnan(e.hi):
        return f"{100 * e.mean:+.1f}"
    text = f"{100 * e.mean:+.1f} [{100 * e.lo:+.1f}, {100 * e.hi:+.1f}]"
    return f"**{text}**" if decide and e.marked else text


def markdown(config: NuisancesConfig, summary: NuisancesSummary, info: dict[str, Any]) -> str:
    decide = not summary.undecidable
    m = summary.metric
    lines = [
        f"# Nuisance study ({summary.preset}, {m}, {config.split} split)",
        "",
        f"> Written by `croptrail nuisances` at commit `{info['commit']}` (croptrail {info['software']}) on "
        f"{info['machine']}; {info['seconds']:.0f} s of scoring.",
        "",
        f"Models trained on clean data and on each nuisance's data, tested on that nuisance's {config.split} "
        f"recordings (the same scenes, frames and sensor noise as the clean ones: only the nuisance differs). Seeds "
        f"{summary.seeds}; {summary.images} labelled eval images in {summary.recordings} recordings; "
        f"{int(config.confidence * 100)} % two-level intervals (seeds x eval recordings), paired. "
        + ("**Bold**: the interval excludes 0." if decide else f"Nothing is marked: {summary.undecidable}."),
        "",
        "Arms: `clean→clean` trained and tested clean; `clean→V` trained clean, tested with nuisance V; `V→V` "
        "trained and tested with V. Regions: all labelled pixels; *affected*: those the nuisance changed (the "
        "simulator's per-pixel ground truth).",
        "",
        "## Clean frames (what the paper claims)",
        "",
        f"| model | {m} |",
        "|---|---|",
        *[f"| {e} | {_score(summary.clean[(e, 'all')])} |" for e in summary.experiments],
        "",
        "| difference | clean→clean |",
        "|---|---|",
        *[f"| {label} | {_diff(e, decide)} |" for label, e in summary.clean_differences],
        "",
    ]
    for r in summary.results:
        v = r.variant
        lines += [
            f"## {v}: {WHAT.get(v, v)}",
            "",
            f"Affected: {100 * r.affected_share:.1f} % of the labelled eval pixels, in {100 * r.frames_affected:.0f} % "
            f"of the labelled eval frames; {100 * r.earlier_affected:.0f} % of the eval samples have an affected "
            "earlier frame.",
            "",
            f"| model | clean→{v} all | clean→{v} affected | {v}→{v} all | {v}→{v} affected |",
            "|---|---|---|---|---|",
        ]
        for e in summary.experiments:
            cells = [r.scores.get((arm, e, reg)) for arm in (f"clean→{v}", f"{v}→{v}") for reg in ("all", "affected")]
            lines.append(f"| {e} | " + " | ".join(_score(c) for c in cells) + " |")
        lines += ["", "| difference | arm | all | affected |", "|---|---|---|---|"]
        grouped: dict[tuple[str, str], dict[str, Estimate]] = {}
        for label, arm, region, est in r.differences:
            grouped.setdefault((label, arm), {})[region] = est
        for (label, arm), by_region in grouped.items():
            lines.append(
                f"| {label} | {arm} | {_diff(by_region.get('all'), decide)} | "
                f"{_diff(by_region.get('affected'), decide) if 'affected' in by_region else '-'} |"
            )
        lines.append("")
    if summary.warnings:
        lines += ["Notes:", "", *[f"- {w}" for w in summary.warnings], ""]
    return "\n".join(lines) + "\n"


def _json(e: Estimate | None) -> dict[str, Any] | None:
    return None if e is None else e.to_json()


def as_json(config: NuisancesConfig, summary: NuisancesSummary, info: dict[str, Any]) -> dict[str, Any]:
    return {
        "provenance": info,
        "preset": summary.preset,
        "metric": summary.metric,
        "seeds": summary.seeds,
        "experiments": summary.experiments,
        "images": summary.images,
        "recordings": summary.recordings,
        "undecidable": summary.undecidable or None,
        "clean": {e: _json(summary.clean[(e, "all")]) for e in summary.experiments},
        "clean_differences": [{"difference": label, **(_json(e) or {})} for label, e in summary.clean_differences],
        "nuisances": [
            {
                "variant": r.variant,
                "what": WHAT.get(r.variant, r.variant),
                "affected_share": r.affected_share,
                "frames_affected": r.frames_affected,
                "earlier_affected": r.earlier_affected,
                "scores": [
                    {"arm": arm, "experiment": e, "region": region, **(_json(est) or {})}
                    for (arm, e, region), est in r.scores.items()
                ],
                "differences": [
                    {"difference": label, "arm": arm, "region": region, **(_json(est) or {})}
                    for label, arm, region, est in r.differences
                ],
            }
            for r in summary.results
        ],
        "notes": summary.warnings,
    }


def figure(path: Path, report: dict[str, Any]) -> None:
    """nuisances.png from nuisances.json: per nuisance, each model's score per arm and region (top) and ST − T per
    arm and region (bottom), with the clean arm's ST − T as the reference line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nuisances = report["nuisances"]
    n = max(1, len(nuisances))
    fig, axes = plt.subplots(2, n, figsize=(3.6 * n + 1, 7.2), squeeze=False)
    clean_st_t = next((d for d in report["clean_differences"] if d["difference"].startswith("st-")), None)
    for col, nz in enumerate(nuisances):
        v = nz["variant"]
        slots = [(f"clean→{v}", "all"), (f"clean→{v}", "affected"), (f"{v}→{v}", "all"), (f"{v}→{v}", "affected")]
        labels = ["clean→V\nall", "clean→V\naffected", "V→V\nall", "V→V\naffected"]
        top, bottom = axes[0][col], axes[1][col]
        for k, e in enumerate(report["experiments"]):
            xs: list[float] = []
            ys: list[float] = []
            errs: list[list[float]] = [[], []]
            for x, (arm, region) in enumerate(slots):
                s = next(
                    (c for c in nz["scores"] if c["arm"] == arm and c["experiment"] == e and c["region"] == region),
                    None,
                )
                if s is None or s.get("mean") is None:
                    continue
                xs.append(x + (k - 1) * 0.2)
                ys.append(s["mean"])
                lo, hi = s.get("lo"), s.get("hi")
                errs[0].append(0 if lo is None else s["mean"] - lo)
                errs[1].append(0 if hi is None else hi - s["mean"])
            top.errorbar(xs, ys, yerr=errs, fmt="o", color=f"C{k}", capsize=3, label=e)
        top.set_xticks(range(len(slots)), labels, fontsize=7)
        top.set_title(f"{v} ({100 * nz['affected_share']:.1f} % px affected)", fontsize=9)
        if col == 0:
            top.set_ylabel(f"{report['metric']} [%]")
            top.legend(fontsize=6, loc="lower left")
        bottom.axhline(0.0, color="k", lw=0.8)
        if clean_st_t is not None and clean_st_t.get("mean") is not None:
            bottom.axhline(clean_st_t["mean"], color="C2", lw=1.0, ls="--", label="ST − T on clean frames")
        st_t = [d for d in nz["differences"] if d["difference"].startswith("st-") and " − t-" in d["difference"]]
        for x, (arm, region) in enumerate(slots):
            d = next((d for d in st_t if d["arm"] == arm and d["region"] == region), None)
            if d is None or d.get("mean") is None:
                continue
            lo, hi = d.get("lo"), d.get("hi")
            bars = None if lo is None or hi is None else [[d["mean"] - lo], [hi - d["mean"]]]
            bottom.errorbar([x], [d["mean"]], yerr=bars, fmt="s", color="C3", capsize=3)
        bottom.set_xticks(range(len(slots)), labels, fontsize=7)
        if col == 0:
            bottom.set_ylabel("ST − T [points]")
            bottom.legend(fontsize=6, loc="lower left")
    fig.suptitle(
        f"Nuisance study ({report['preset']}): {len(report['seeds'])} seed(s), 95 % intervals over seeds and eval "
        "recordings" + (" (nothing decidable)" if report["undecidable"] else ""),
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(config: NuisancesConfig, summary: NuisancesSummary, stores: dict[str, dict[str, str]]) -> None:
    info = {
        "commit": commit(),
        "software": software_version(),
        "machine": f"{platform.node() or 'unknown host'} ({platform.machine()}, {_cores()} cores)",
        "seconds": summary.seconds,
        "data_sets": stores,
        "checkpoints": config.checkpoints,
    }
    with atomic_directory(config.out_dir) as folder:
        (folder / "nuisances.md").write_text(markdown(config, summary, info))
        report = as_json(config, summary, info)
        (folder / "nuisances.json").write_text(json.dumps(report, indent=2) + "\n")
        figure(folder / "nuisances.png", report)


def _cores() -> int:
    import os

    return os.cpu_count() or 0
