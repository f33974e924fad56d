"""The refine report: metrics per recording and source, gate statistics, TUM files and PNG plots.

Layout of ``<report>/``::

    refine.json                          metrics of every recording (DVC metrics file)
    tum/<recording>/<source>.tum         every trajectory (T_odom_base), for evo
    plots/<recording>_trajectories.png   top-down (x-y) view of all sources
    plots/<recording>_pair_errors.png    per-pair translation error vs frame index (1 and delta_max frames)
    plots/<recording>_alignment.png      GT-free: median depth / grey residual per source after warping i -> i+gap

The report folder is written beside its destination and renamed into place, like the stores.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from data_schema.geometry import invert, write_tum
from data_schema.spec import POSE_SOURCES, STATUS_NAMES
from data_schema.storage.atomic import atomic_directory
from data_schema.store import read
from stages.refine.config import RefineConfig
from stages.refine.errors import RefineError
from stages.refine.metrics import ate, camera_motions, reprojection_px, rpe, stats
from stages.refine.quality import FLAG_IMU, FLAG_KISS, FLAG_RETRY, PRUNED, REFINED

if TYPE_CHECKING:
    from data_schema.raw import RawRecording
    from stages.refine.output import RecordingOutput

SOURCE_ORDER = POSE_SOURCES
COLOURS = {
    "wheel": "tab:orange",
    "refined": "tab:blue",
    "kiss_icp": "tab:green",
    "rgbd_odom": "tab:purple",
    "gt": "black",
}
#: Shading of the pairs that fell back to the prior (RGBA: visible, yet the lines show through).
FALLBACK_FACE = (0.84, 0.15, 0.16, 0.28)


# -------------------------------------------------------------------------------------------- measure


def measure(out: RecordingOutput, config: RefineConfig) -> dict[str, Any]:
    """RPE (1 and delta_max frames), ATE and reprojection error per source, plus gate statistics."""
    E = out.camera.T_base_camera
    ref_name = out.reference
    reference = out.trajectories[ref_name]
    gaps = sorted({1, config.delta_max})
    sources: dict[str, Any] = {}
    for name in SOURCE_ORDER:
        if name not in out.trajectories or name == ref_name:
            continue
        traj = out.trajectories[name]
        if not np.isfinite(traj).all(axis=(1, 2)).any():
            sources[name] = {"available": False}
            continue
        entry: dict[str, Any] = {"rpe": {}, "ate_m": ate(traj, reference)}
        for gap in gaps:
            t_err, r_err = rpe(traj, reference, E, gap)
            entry["rpe"][str(gap)] = {"translation_m": stats(t_err), "rotation_deg": stats(r_err)}
        entry["reprojection_px"] = {str(config.delta_max): stats(_pixel_errors(out, traj, reference, config.delta_max))}
        sources[name] = entry
    return {
        "frames": int(out.stamp_ns.size),
        "pairs": int(len(out.pairs.edges)),
        "reference": ref_name,
        "prior": out.prior_kind,
        "median_depth_m": _float(out.depth_median),
        "sources": sources,
        "gate": gate_statistics(out),
        "cross_checks": _cross_checks(out),
        "fusion": {
            "method": config.graph.fusion,
            "converged": out.fusion.converged,
            "message": out.fusion.message,
            "wheel_noise": out.fusion.wheel_noise,
        },
        "seconds_estimating": out.seconds,
        "warnings": out.warnings,
    }


#: Pairs per gap and recording whose alignment residual the report measures (evenly spread), and the pixel
#: stride of the samples (4: ~19k per 640x480 pair; a median needs no more, and the main process does this serially).
ALIGNMENT_PAIRS = 16
ALIGNMENT_STRIDE = 4


def alignment(out: RecordingOutput, recording: RawRecording, config: RefineConfig) -> dict[str, Any]:
    """GT-free alignment quality per source and gap (1 and delta_max): median depth (mm) and photometric
    (grey x 1000) residuals after moving frame i into frame i+gap (``stages.refine.alignment``)."""
    from stages.refine.alignment import pair_residual, pairs_to_measure
    from stages.refine.frames import depth_metres, to_grey

    gaps = sorted({1, config.delta_max})
    plan = {gap: pairs_to_measure(len(out.stamp_ns), gap, ALIGNMENT_PAIRS) for gap in gaps}
    needed = sorted({int(f) for gap, starts in plan.items() for i in starts for f in (i, i + gap)})
    if not needed:
        return {}
    frames = {}
    for f in needed:
        frames[f] = (depth_metres(read(recording.depth, f), config), to_grey(read(recording.rgb, f)))
    E = out.camera.T_base_camera
    result: dict[str, Any] = {}
    for name in SOURCE_ORDER:
        poses = out.trajectories.get(name)
        if poses is None:
            continue
        entry: dict[str, Any] = {}
        for gap, starts in plan.items():
            residuals = []
            for i in starts:
                j = int(i + gap)
                T = invert(E) @ invert(poses[j]) @ poses[int(i)] @ E
                residuals.append(
                    pair_residual(
                        frames[int(i)][0],
                        frames[int(i)][1],
                        frames[j][0],
                        frames[j][1],
                        out.camera.K,
                        T,
                        stride=ALIGNMENT_STRIDE,
                    )
                )
            depth = [r.depth_m for r in residuals if np.isfinite(r.depth_m)]
            photo = [r.photometric for r in residuals if np.isfinite(r.photometric)]
            entry[str(gap)] = {
                "pairs": len(residuals),
                "depth_residual_mm": _float(1000 * np.median(depth)) if depth else None,
                "photometric_residual": _float(float(np.median(photo))) if photo else None,
            }
        result[name] = entry
    return result


def gate_statistics(out: RecordingOutput) -> dict[str, Any]:
    """Counts per status for consecutive and gap pairs; with ground truth, how often the gate was wrong.

    ``wrong_accept_rate``: accepted estimates whose camera-motion error (vs ground truth) exceeds the
    prior's, over all accepted estimates. ``wrong_reject_rate``: rejected estimates (with an estimate)
    that were in fact better than the prior, over those rejections.
    """
    gaps = out.pairs.edges[:, 1] - out.pairs.edges[:, 0]
    result: dict[str, Any] = {}
    for label, mask in (("consecutive", gaps == 1), ("gap", gaps > 1)):
        counts = {name: int(((out.pairs.status == code) & mask).sum()) for code, name in enumerate(STATUS_NAMES)}
        total = int(mask.sum())
        result[label] = {
            "pairs": total,
            "status": counts,
            "accept_rate": _float(counts["refined"] / total) if total else None,
            "accepted_on_geometric_retry": int((((out.pairs.flags & FLAG_RETRY) > 0) & mask).sum()),
        }
    gt = out.trajectories.get("gt")
    if gt is None or not len(out.pairs.edges):
        result["wrong_accept_rate"] = None
        return result
    E = out.camera.T_base_camera
    i, j = out.pairs.edges[:, 0], out.pairs.edges[:, 1]
    truth = invert(E) @ invert(gt[j]) @ gt[i] @ E
    ok = np.isfinite(truth).all(axis=(1, 2))
    has_est = np.isfinite(out.estimate).all(axis=(1, 2)) & ok
    err_est = np.full(len(out.pairs.edges), np.nan)
    err_prior = np.full(len(out.pairs.edges), np.nan)
    err_est[has_est] = np.linalg.norm((invert(truth[has_est]) @ out.estimate[has_est])[:, :3, 3], axis=1)
    err_prior[ok] = np.linalg.norm((invert(truth[ok]) @ out.pairs.prior[ok])[:, :3, 3], axis=1)
    accepted = ((out.pairs.status == REFINED) | (out.pairs.status == PRUNED)) & has_est
    rejected = ~accepted & has_est
    wrong = accepted & (err_est > err_prior)
    missed = rejected & (err_est < err_prior)
    result.update(
        {
            "accepted": int(accepted.sum()),
            "wrong_accepts": int(wrong.sum()),
            "wrong_accept_rate": _float(wrong.sum() / accepted.sum()) if accepted.any() else None,
            "wrong_accepts_by_more_than_1mm": int((accepted & (err_est > err_prior + 1e-3)).sum()),
            "rejected_with_estimate": int(rejected.sum()),
            "wrong_reject_rate": _float(missed.sum() / rejected.sum()) if rejected.any() else None,
            "accepted_error_m": stats(err_est[accepted]),
            "accepted_prior_error_m": stats(err_prior[accepted]),
        }
    )
    return result


def _cross_checks(out: RecordingOutput) -> dict[str, Any]:
    consecutive = (out.pairs.edges[:, 1] - out.pairs.edges[:, 0]) == 1
    run = out.kiss.result
    kiss: dict[str, Any] = (
        {"status": "disabled", "message": "kiss-icp cross-check disabled"}
        if run is None
        else {"status": run.status, "message": run.message, "frames": run.frames_done, "seconds": run.seconds}
    )
    kiss.update(out.kiss.tracking)
    if "kiss_icp" in out.trajectories:
        flagged = np.flatnonzero((out.pairs.flags & FLAG_KISS).astype(bool) & consecutive)
        kiss["disagreeing_consecutive_pairs"] = int(len(flagged))
        kiss["disagreeing_frames"] = [int(out.pairs.edges[k, 0]) for k in flagged[:50]]
    flagged = np.flatnonzero((out.pairs.flags & FLAG_IMU).astype(bool))
    imu = {
        "flagged_pairs": int(len(flagged)),
        "flagged": [[int(out.pairs.edges[k, 0]), int(out.pairs.edges[k, 1])] for k in flagged[:50]],
    }
    return {"kiss_icp": kiss, "imu": imu}


def _pixel_errors(out: RecordingOutput, traj: np.ndarray, reference: np.ndarray, gap: int) -> np.ndarray:
    """Mean reprojection error (px) of each frame's probe points over ``gap`` frames, estimate vs reference."""
    E = out.camera.T_base_camera
    est = camera_motions(traj, E, gap)
    ref = camera_motions(reference, E, gap)
    values = np.full(len(est), np.nan)
    for i in range(len(est)):
        if i in out.probes and np.isfinite(est[i]).all() and np.isfinite(ref[i]).all():
            values[i] = reprojection_px(out.probes[i], out.camera.K, est[i], ref[i])
    return values


def _float(value: float) -> float | None:
    return float(value) if value is not None and np.isfinite(value) else None


# ---------------------------------------------------------------------------------------------- write


def write_report(folder: str, config: RefineConfig, outputs: list[RecordingOutput]) -> Path:
    dest = Path(folder)
    if dest.exists() and not dest.is_dir():
        raise RefineError(f"the report path {dest} exists and is not a folder; choose another --report.")
    if dest.exists() and any(dest.iterdir()) and not (dest / "refine.json").exists():
        raise RefineError(
            f"refusing to replace {dest}: it is not empty and holds no refine.json (not a refine report). "
            "Choose another --report folder."
        )
    try:
        with atomic_directory(dest) as tmp:
            summary = {
                "method": config.method,
                "polish": config.polish,
                "downscale": config.downscale,
                "delta_max": config.delta_max,
                "fusion": config.graph.fusion,
                "gaps": config.gap_list,
                "recordings": {o.name: o.metrics for o in outputs},
                "overall": _overall(outputs, config),
            }
            (tmp / "refine.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
            for out in outputs:
                folder_tum = tmp / "tum" / out.name
                folder_tum.mkdir(parents=True)
                for source, poses in out.trajectories.items():
                    ok = np.isfinite(poses).all(axis=(1, 2))
                    if ok.any():
                        write_tum(folder_tum / f"{source}.tum", out.stamp_ns[ok], poses[ok])
            (tmp / "plots").mkdir()
            for out in outputs:
                plot_alignment(out, tmp / "plots" / f"{out.name}_alignment.png")
                plot_trajectories(out, tmp / "plots" / f"{out.name}_trajectories.png")
                plot_pair_errors(out, config, tmp / "plots" / f"{out.name}_pair_errors.png")
    except OSError as exc:
        raise RefineError(f"cannot write the report to {dest}: {exc}") from None
    return dest


def _overall(outputs: list[RecordingOutput], config: RefineConfig) -> dict[str, Any]:
    """Medians pooled over recordings: the figures the benchmark and DVC compare."""
    gap = str(config.delta_max)
    result: dict[str, Any] = {}
    for source in ("wheel", "refined", "kiss_icp"):
        values = [
            o.metrics["sources"][source]["rpe"][gap]["translation_m"]["median"]
            for o in outputs
            if source in o.metrics["sources"]
            and o.metrics["sources"][source].get("rpe")
            and o.metrics["sources"][source]["rpe"][gap]["translation_m"]["median"] is not None
        ]
        result[f"{source}_rpe{gap}_translation_median_m"] = float(np.median(values)) if values else None
    w, r = result.get(f"wheel_rpe{gap}_translation_median_m"), result.get(f"refined_rpe{gap}_translation_median_m")
    result["refined_over_wheel"] = r / w if w and r is not None else None
    accepted = sum(o.metrics["gate"].get("accepted", 0) or 0 for o in outputs)
    wrong = sum(o.metrics["gate"].get("wrong_accepts", 0) or 0 for o in outputs)
    result["wrong_accept_rate"] = wrong / accepted if accepted else None
    for source in ("wheel", "refined", "kiss_icp", "gt"):
        for g in sorted({1, config.delta_max}):
            values = [
                o.metrics.get("alignment", {}).get(source, {}).get(str(g), {}).get("depth_residual_mm") for o in outputs
            ]
            values = [v for v in values if v is not None]
            if values:
                result[f"{source}_alignment{g}_depth_residual_median_mm"] = float(np.median(values))
    return result


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> None:
    fig.savefig(path)
    _pyplot().close(fig)


#: Margin around the trajectories in the top-down view: this share of their larger extent, at least MIN_MARGIN_M.
MARGIN = 0.05
MIN_MARGIN_M = 0.05
#: Below this height/width ratio of the trajectories the top-down view spans the figure's width above the drift.
FLAT = 0.5
#: Lower end of the drift axis (log scale), mm: the aligned first frame is 0 by construction.
DRIFT_FLOOR_MM = 0.1


def align_first_pose(poses: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``poses`` moved rigidly (SE(3)) so that their first pose valid in both equals the reference's there; all
    NaN when there is no such frame."""
    both = np.flatnonzero(np.isfinite(poses).all(axis=(1, 2)) & np.isfinite(reference).all(axis=(1, 2)))
    if not len(both):
        return np.full_like(poses, np.nan)
    k = int(both[0])
    aligned: np.ndarray = reference[k] @ invert(poses[k]) @ poses
    return aligned


def top_down_limits(xy: list[np.ndarray]) -> tuple[tuple[float, float], tuple[float, float]]:
    """(x, y) limits around every point of ``xy`` (lists of [n, 2] positions) with a margin of MARGIN of the
    larger extent (at least MIN_MARGIN_M), so that an equal-aspect view fits the trajectories."""
    points = np.concatenate([p for p in xy if len(p)]) if any(len(p) for p in xy) else np.zeros((1, 2))
    lo, hi = points.min(axis=0), points.max(axis=0)
    margin = max(MARGIN * float((hi - lo).max()), MIN_MARGIN_M)
    return (float(lo[0] - margin), float(hi[0] + margin)), (float(lo[1] - margin), float(hi[1] + margin))


def plot_trajectories(out: RecordingOutput, path: Path) -> None:
    _save(trajectories_figure(out), path)


def trajectories_figure(out: RecordingOutput) -> Any:
    """Top-down (x-y) view of every source, to scale (equal aspect, limits fitted to the trajectories with a
    margin), and each source's distance from the reference position per frame after aligning its first pose onto
    the reference's (SE(3)), which shows the drift the to-scale view cannot. A flat trajectory (a straight run)
    gets the figure's width above the drift plot; a compact one sits beside it."""
    plt = _pyplot()
    reference = out.trajectories[out.reference]
    shown = []
    for name in SOURCE_ORDER:
        poses = out.trajectories.get(name)
        if poses is None:
            continue
        ok = np.isfinite(poses).all(axis=(1, 2))
        if ok.any():
            shown.append((name, poses, ok))
    xlim, ylim = top_down_limits([poses[ok, :2, 3] for _, poses, ok in shown])
    ratio = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    if ratio < FLAT:
        fig = plt.figure(figsize=(13, 4.2 + 12 * max(ratio, 0.08)), dpi=110, layout="constrained")
        ax, ax_err = fig.subplots(2, 1, gridspec_kw={"height_ratios": [max(ratio, 0.08) * 3.2, 1]})
    else:
        fig = plt.figure(figsize=(13, 5.5), dpi=110, layout="constrained")
        ax, ax_err = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.2, 1]})
    for name, poses, ok in shown:
        xy = poses[ok, :2, 3]
        ax.plot(
            xy[:, 0], xy[:, 1], "-", color=COLOURS[name], lw=2.2 if name == "refined" else 1.4, label=name, alpha=0.85
        )
        ax.plot(xy[:1, 0], xy[:1, 1], "o", color=COLOURS[name], ms=4)
        if name != out.reference:
            aligned = align_first_pose(poses, reference)
            both = np.isfinite(aligned).all(axis=(1, 2)) & np.isfinite(reference).all(axis=(1, 2))
            dist = np.linalg.norm(aligned[both, :3, 3] - reference[both, :3, 3], axis=1)
            ax_err.plot(
                np.flatnonzero(both),
                1000 * np.maximum(dist, DRIFT_FLOOR_MM / 1000),
                "-",
                color=COLOURS[name],
                lw=1.4,
                label=name,
            )
    refined = out.trajectories["refined"]
    fallback = np.flatnonzero(
        (out.pairs.status != REFINED)
        & ((out.pairs.edges[:, 1] - out.pairs.edges[:, 0]) == 1)
        & (out.pairs.status != PRUNED)
    )
    if len(fallback):
        p = refined[out.pairs.edges[fallback, 0], :2, 3]
        ax.plot(p[:, 0], p[:, 1], "x", color="red", ms=6, label=f"fallback ({len(fallback)} pairs)")
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m] (odom)")
    ax.set_ylabel("y [m] (odom)")
    ax.set_title(f"top-down, to scale ({xlim[1] - xlim[0]:.2f} m x {ylim[1] - ylim[0]:.2f} m shown)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0)
    ax_err.set_yscale("log")
    ax_err.set_ylim(bottom=DRIFT_FLOOR_MM)
    ax_err.set_xlabel("frame index")
    ax_err.set_ylabel(f"distance from {out.reference} position [mm]")
    ax_err.set_title(
        f"drift: each source aligned to {out.reference} at its first frame (SE(3), first pose onto first pose)"
    )
    ax_err.grid(alpha=0.3, which="both")
    if ax_err.lines:
        ax_err.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0)
    fig.suptitle(f"{out.name}: trajectories (T_odom_base)")
    return fig


def plot_alignment(out: RecordingOutput, path: Path) -> None:
    """Median depth and photometric residual per source and gap: the GT-free measure a user can read on any bag."""
    plt = _pyplot()

    table = out.metrics.get("alignment") or {}
    sources = [s for s in SOURCE_ORDER if s in table]
    gaps = sorted({g for s in sources for g in table[s]}, key=int)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    width = 0.8 / max(len(sources), 1)
    for ax, key, label in (
        (axes[0], "depth_residual_mm", "median |depth residual| [mm]"),
        (axes[1], "photometric_residual", "median |grey residual| (0..1)"),
    ):
        for s_i, source in enumerate(sources):
            values = [table[source][g][key] for g in gaps]
            x = np.arange(len(gaps)) + (s_i - (len(sources) - 1) / 2) * width
            ax.bar(x, [np.nan if v is None else v for v in values], width, color=COLOURS[source], label=source)
        ax.set_xticks(np.arange(len(gaps)), [f"gap {g}" for g in gaps])
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=8)
    fig.suptitle(
        f"{out.name}: alignment after moving frame i into frame i+gap (lower is better; no ground truth needed)"
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_pair_errors(out: RecordingOutput, config: RefineConfig, path: Path) -> None:
    _save(pair_errors_figure(out, config), path)


def _runs(frames: np.ndarray) -> list[tuple[int, int]]:
    """Consecutive runs ``(first, last)`` of sorted frame indices."""
    runs: list[tuple[int, int]] = []
    for k in np.sort(frames.astype(int)):
        if runs and k == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], int(k))
        else:
            runs.append((int(k), int(k)))
    return runs


def pair_errors_figure(out: RecordingOutput, config: RefineConfig) -> Any:
    """Per-pair translation error of each source's camera motion against the reference (1 and delta_max frames);
    the pairs that fell back to the prior shaded (red, hatched, in the legend); legends beside the axes."""
    from matplotlib.patches import Patch

    plt = _pyplot()
    reference = out.trajectories[out.reference]
    E = out.camera.T_base_camera
    gaps = sorted({1, config.delta_max})
    fig = plt.figure(figsize=(10.5, 3.2 * len(gaps)), dpi=110, layout="constrained")
    axes = fig.subplots(len(gaps), 1, sharex=True, squeeze=False)
    for ax, gap in zip(axes[:, 0], gaps, strict=True):
        for name in SOURCE_ORDER:
            if name == out.reference or name not in out.trajectories:
                continue
            t_err, _ = rpe(out.trajectories[name], reference, E, gap)
            if not np.isfinite(t_err).any():
                continue
            ax.plot(np.arange(len(t_err)), 1000 * np.maximum(t_err, 1e-6), "-", color=COLOURS[name], lw=1.2, label=name)
        mask = (out.pairs.edges[:, 1] - out.pairs.edges[:, 0]) == gap
        bad = out.pairs.edges[mask & (out.pairs.status != REFINED) & (out.pairs.status != PRUNED), 0]
        for first, last in _runs(bad):
            ax.axvspan(first - 0.5, last + 0.5, facecolor=FALLBACK_FACE, edgecolor="tab:red", hatch="///", lw=0)
        handles, labels = ax.get_legend_handles_labels()
        if len(bad):
            handles.append(Patch(facecolor=FALLBACK_FACE, edgecolor="tab:red", hatch="///", lw=0))
            labels.append(f"fell back to the prior ({len(bad)} of {int(mask.sum())} pairs)")
        ax.set_ylabel(f"translation error [mm]\nover {gap} frame(s)")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
        if handles:
            ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0)
    axes[-1, 0].set_xlabel("source frame index i (shaded, hatched: the pair fell back to the prior)")
    fig.suptitle(f"{out.name}: relative camera motion error vs {out.reference}")
    return fig
