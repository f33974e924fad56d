"""The study's report: ``mechanism.md`` (tables), ``mechanism.json`` (everything measured) and ``mechanism.png``
(bars with their intervals), written to a temporary folder and renamed into place as a whole."""

from __future__ import annotations

import json
from typing import Any

from data_schema.atomic import atomic_directory
from data_schema.store import software_version
from stages.study.config import StudyConfig

FILES = {"markdown": "mechanism.md", "json": "mechanism.json", "figure": "mechanism.png"}
NAME = {"wiou": "wIoU", "miou": "mIoU"}


def _cell(value: float, bounds: list[float]) -> str:
    return f"{100 * value:.1f} [{100 * bounds[0]:.1f}, {100 * bounds[1]:.1f}]"


def _diff(entry: dict[str, Any]) -> str:
    mark = " *" if entry["excludes_zero"] else ""
    lo, hi = entry["interval"]
    return f"{100 * entry['difference']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]{mark}"


def markdown(results: dict[str, Any], config: StudyConfig) -> str:
    metric = results["metric"]
    name = NAME[metric]
    conf = int(round(100 * results["bootstrap"]["confidence"]))
    d = results["diagnostics"]
    lines = [
        f"# Mechanism check: does the registration carry information? ({results['preset']})",
        "",
        f"Labelled frames carry saturated glare patches (R = G = B = 255) over soil and plants; their labels keep the "
        f"true class, the frames before are clean. **Affected pixels** = the patches of the labelled frame "
        f"({100 * d['affected_share_of_labelled_pixels']:.1f} % of the labelled eval pixels, in "
        f"{d['images_with_affected_pixels']} of {results['eval_images']} eval images). {name} [%] with {conf} % "
        "bootstrap "
        f"intervals over the {results['eval_images']} eval images ({', '.join(results['eval_recordings'])}), "
        f"{results['bootstrap']['resamples']} resamples paired by image across models, seed "
        f"{results['bootstrap']['seed']}.",
        "",
        f"| model | affected {name} | overall {name} | unaffected {name} |",
        "|---|---:|---:|---:|",
    ]
    for row in results["rows"].values():
        lines.append(
            f"| {row['display']} | "
            + " | ".join(_cell(row[r][metric], row[r][f"{metric}_interval"]) for r in ("affected", "overall", "clean"))
            + " |"
        )
    lines += [
        "",
        f"Paired differences, {name} points [{conf} % interval] (* = the interval excludes 0):",
        "",
        "| difference | affected | overall | unaffected |",
        "|---|---:|---:|---:|",
    ]
    for label, entry in results["differences"].items():
        lines.append(
            f"| {label} | " + " | ".join(_diff(entry[r][metric]) for r in ("affected", "overall", "clean")) + " |"
        )
    v = results["verdict"]
    checks = v["checks"]
    yes = {True: "yes", False: "**no**"}
    lines += [
        "",
        "## Expected if the registration carries information",
        "",
        f"- ST-Atte > T-Atte > UNet on the affected pixels: {yes[checks['st_gt_t_gt_unet_on_affected']]}",
        f"- ST-Atte − T-Atte ≥ +{v['target_gain_points']:g} points on the affected pixels: "
        f"{yes[checks['st_minus_t_at_least_target']]}; its interval excludes 0: "
        f"{yes[checks['st_minus_t_interval_excludes_zero']]}",
        f"- the ablation (Δ = I) within T-Atte's interval: {yes[checks['ablation_within_t_interval']]}; "
        f"ablation − T-Atte interval contains 0: {yes[checks['ablation_minus_t_interval_contains_zero']]}",
        f"- **target met: {'yes' if v['target_met'] else 'no'}**",
        "",
        "## Conditions",
        "",
        f"- motion of the last pair (predecessor -> labelled frame) at the network input {d['network_input'][0]}x"
        f"{d['network_input'][1]}: mean {d['last_pair_motion_px_at_network_input']['mean']:.1f} px, median "
        f"{d['last_pair_motion_px_at_network_input']['median']:.1f} px, range "
        f"{d['last_pair_motion_px_at_network_input']['min']:.1f}-"
        f"{d['last_pair_motion_px_at_network_input']['max']:.1f} px; "
        f"frame gap {d['last_pair_frame_gap']['min']}-{d['last_pair_frame_gap']['max']} (mean "
        f"{d['last_pair_frame_gap']['mean']:.1f})",
        f"- ablation predictions identical to T-Atte's: {100 * d['ablation_predictions_identical_to_t_atte']:.2f} % "
        "of pixels",
        f"- Δ from the `{config.odometry}` poses; spacing random (δ ~ U{{1..6}}), N = 5",
        "- training seconds per model: " + ", ".join(f"{k} {v:.0f}" for k, v in results["train_seconds"].items()),
        f"- study wall time {results['seconds'] / 60:.1f} min (steps: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in results["step_seconds"].items())
        + ")",
        f"- load average: {results['load']['start_1min']} at the start; 1/5/15 min "
        f"{results['load']['end_1min_5min_15min']} "
        f"at the end, on {results['load']['cpus']} CPUs",
        f"- croptrail {results['software']}",
    ]
    if results.get("notes"):
        lines += ["", "Notes:", ""] + [f"- {n}" for n in results["notes"]]
    return "\n".join(lines) + "\n"


def figure(path: Any, results: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    metric = results["metric"]
    rows = results["rows"]
    names = list(rows)
    labels = {
        "unet": "UNet",
        "t-atte": "T-Atte",
        "st-atte": "ST-Atte",
        "st-atte-identity": "ST-Atte\nΔ = I (ablation)",
        "st-atte@identity": "ST-Atte\ntested Δ = I",
    }
    x = np.arange(len(names))
    width = 0.38
    fig, ax = plt.subplots(figsize=(8.2, 4.0))
    highest = 0.0
    for offset, region, colour, title in (
        (-width / 2, "affected", "#d95f02", "affected pixels (glare)"),
        (width / 2, "overall", "#1b9e77", "all labelled pixels"),
    ):
        values = np.array([100 * rows[n][region][metric] for n in names])
        lo = np.array([100 * rows[n][region][f"{metric}_interval"][0] for n in names])
        hi = np.array([100 * rows[n][region][f"{metric}_interval"][1] for n in names])
        ax.bar(
            x + offset,
            values,
            width,
            color=colour,
            label=title,
            yerr=np.vstack([values - lo, hi - values]),
            capsize=4,
            ecolor="#333333",
        )
        for xi, v, top in zip(x + offset, values, hi, strict=False):
            ax.text(xi, top + 0.8, f"{v:.1f}", ha="center", va="bottom", fontsize=7)
        highest = max(highest, float(hi.max()))
    ax.set_xticks(x, [labels.get(n, n) for n in names], fontsize=8)
    conf = int(round(100 * results["bootstrap"]["confidence"]))
    ax.set_ylabel(f"{NAME[metric]} [%]")
    ax.set_title(
        f"Mechanism check ({results['preset']}, {results['eval_images']} eval images, {conf} % bootstrap intervals)",
        fontsize=10,
    )
    ax.set_ylim(0, min(100.0, highest + 12))
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(config: StudyConfig, results: dict[str, Any]) -> None:
    results["software"] = software_version()
    results["config"] = config.model_dump(mode="json")
    with atomic_directory(config.report_dir) as tmp:
        (tmp / FILES["json"]).write_text(json.dumps(results, indent=2, allow_nan=True) + "\n")
        (tmp / FILES["markdown"]).write_text(markdown(results, config))
        figure(tmp / FILES["figure"], results)
