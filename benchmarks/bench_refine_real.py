"""Benchmark of ``croptrail refine`` on real RGB-D frames, against its targets.

    .venv/bin/python benchmarks/bench_refine_real.py [--workers 2] [--work DIR] [--config JSON] [--quick]

Data: ``../shared/data/real/tum_fr1_rpy`` (40 Kinect frames, handheld, rotation-dominant) and
``../shared/data/real/7scenes_redkitchen`` (120 Kinect frames, translation-dominant; byte-repeated frames
dropped), each at the native 30 Hz and at every 4th frame. Wheel-like priors are made from the
reference poses (``real_data.py``: ``smooth`` = scale error + slip burst, ``rough`` = plus yaw and
translation noise per frame). Every case is written into a raw store and refined by the real stage
(``stages.refine.run``) with the params.yaml defaults (``--config`` JSON on top).

Printed per case, for wheel, refined and the reference poses: the median depth residual (mm) and
photometric residual (grey x 1000) after moving frame i into frame i+gap, at gaps 1 and 6 (alignment,
the primary measure: the reference poses have millimetres of error themselves), and the median RPE
(mm, deg) against the reference. Then wide-baseline pairs (~0.1-0.35 m / ~3-20 deg apart) with a bad prior
(10 % scale, 3 deg yaw, 3 cm): relative-pose error of wheel and refined. Targets:

- refined never aligns worse than wheel (every case, gap);
- rough priors: refined's gap-6 depth residual <= 1.25 x the reference poses';
- wide baselines: refined pose error <= 0.6 x wheel's;
- speed: consecutive pairs per second of the whole stage (gap edges, kiss-icp, fusion, store and report
  included) with ``--workers`` processes at 640x480.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import real_data  # noqa: E402

from data_schema.geometry import invert  # noqa: E402
from pipeline.context import stage_context  # noqa: E402
from stages.refine import RefineConfig  # noqa: E402
from stages.refine import run as refine  # noqa: E402
from stages.refine.alignment import pair_residual  # noqa: E402
from stages.refine.frames import to_grey  # noqa: E402
from stages.refine.metrics import rpe  # noqa: E402
from stages.runtime import NullProgress  # noqa: E402

GAPS = (1, 6)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--work", default="/tmp/croptrail-bench-refine-real")
    parser.add_argument("--config", default="{}", help="refine settings on top of params.yaml's, JSON")
    parser.add_argument("--quick", action="store_true", help="only the every-4th-frame cases and the wide pairs")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()
    if not real_data.available():
        print(
            f"the real recordings are not there ({real_data.REAL}); this benchmark needs "
            "../shared/data/real/tum_fr1_rpy and 7scenes_redkitchen",
            file=sys.stderr,
        )
        return 2
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    overrides = json.loads(args.config)
    sequences = [real_data.load_tum_fr1_rpy(), real_data.load_7scenes_redkitchen()]
    load = os.getloadavg()[0]
    rows, speed = [], []
    for seq in sequences:
        for every in (4,) if args.quick else (1, 4):
            sub = seq if every == 1 else seq.every(every)
            for kind in ("smooth", "rough"):
                row, pairs_per_s = _case(work, sub, kind, overrides, args.workers)
                rows.append(row)
                speed.append(pairs_per_s)
    wide = _wide_pairs(work, sequences, overrides, args.workers)
    _print(rows, wide, speed, load, os.getloadavg()[0])
    if args.json:
        Path(args.json).write_text(json.dumps({"cases": rows, "wide": wide, "pairs_per_s": speed}, indent=2))
    return 0


def _config(raw: Path, out: Path, overrides: dict, report: Path | None = None) -> RefineConfig:
    from pipeline.params import read_params

    params, _ = read_params(Path(__file__).resolve().parents[1] / "params.yaml")
    section = dict(params.get("refine") or {})
    section.update(overrides)
    section.update({"raw": str(raw), "out": str(out), "report": None if report is None else str(report)})
    return RefineConfig.model_validate(section)


def _case(work: Path, seq: real_data.RealSequence, kind: str, overrides: dict, workers: int) -> tuple[dict, float]:
    reference = seq.base_poses
    wheel = real_data.make_prior(reference, kind)
    name = f"{seq.name}_{kind}"
    raw = real_data.write_raw(work / f"{name}.raw.zarr", seq, wheel, gt=reference)
    config = _config(raw, work / f"{name}.poses.zarr", overrides)
    started = time.perf_counter()
    with stage_context(workers=workers, progress=NullProgress()) as ctx:
        summary = refine(config, ctx)
    seconds = time.perf_counter() - started
    out = summary.recordings[0]
    trajectories = {"wheel": wheel, "refined": out.trajectories["refined"], "reference": reference}
    if "kiss_icp" in out.trajectories:
        trajectories["kiss_icp"] = out.trajectories["kiss_icp"]
    depth = seq.depth_mm.astype(np.float32) * np.float32(1e-3)
    grey = np.stack([to_grey(c) for c in seq.rgb])
    E = real_data.T_BASE_CAMERA
    row: dict = {"case": name, "frames": len(seq.stamp_ns), "seconds": seconds, "status": _status(out)}
    for source, poses in trajectories.items():
        entry: dict = {}
        for gap in GAPS:
            if len(poses) <= gap:
                continue
            residuals = [
                pair_residual(
                    depth[i],
                    grey[i],
                    depth[i + gap],
                    grey[i + gap],
                    seq.K,
                    invert(E) @ invert(poses[i + gap]) @ poses[i] @ E,
                )
                for i in range(len(poses) - gap)
            ]
            entry[f"depth_mm_{gap}"] = 1000 * float(np.nanmedian([r.depth_m for r in residuals]))
            entry[f"photo_{gap}"] = 1000 * float(np.nanmedian([r.photometric for r in residuals]))
            if source != "reference":
                t_err, r_err = rpe(poses, reference, E, gap)
                entry[f"rpe_mm_{gap}"] = 1000 * float(np.nanmedian(t_err))
                entry[f"rpe_deg_{gap}"] = float(np.nanmedian(r_err))
        row[source] = entry
    kiss = out.metrics.get("cross_checks", {}).get("kiss_icp", {})
    row["kiss_icp_status"] = (
        kiss.get("status")
        if kiss.get("status") != "ok"
        else ("tracking" if kiss.get("tracking") else f"not tracking ({kiss.get('reason', '')[:70]})")
    )
    return row, (len(seq.stamp_ns) - 1) / seconds


def _status(out) -> dict:  # noqa: ANN001
    from stages.refine.quality import STATUS_NAMES

    return {
        name: int((out.pairs.status == code).sum())
        for code, name in enumerate(STATUS_NAMES)
        if (out.pairs.status == code).any()
    }


def _wide_pairs(work: Path, sequences: list[real_data.RealSequence], overrides: dict, workers: int) -> list[dict]:
    """Two-frame recordings far apart, with a bad prior on their motion."""
    picks = {
        "tum_fr1_rpy": [(0, 11), (10, 21), (20, 31), (28, 39)],
        "7scenes_redkitchen": [(0, 45), (20, 65), (40, 85), (60, 105)],
    }
    rng = np.random.default_rng(7)
    rows = []
    E = real_data.T_BASE_CAMERA
    for seq in sequences:
        for i, j in picks[seq.name]:
            if j >= len(seq.stamp_ns):
                continue
            ref = seq.base_poses[[i, j]]
            T_bad = real_data.bad_pair_prior(invert(ref[0]) @ ref[1], rng)
            wheel = np.stack([ref[0], ref[0] @ T_bad])
            pair = real_data.RealSequence(
                f"{seq.name}_{i}_{j}",
                seq.rgb[[i, j]],
                seq.depth_mm[[i, j]],
                seq.K,
                seq.stamp_ns[[i, j]],
                seq.T_world_camera[[i, j]],
            )
            raw = real_data.write_raw(work / f"{pair.name}.raw.zarr", pair, wheel, gt=ref)
            config = _config(raw, work / f"{pair.name}.poses.zarr", overrides)
            with stage_context(workers=workers, progress=NullProgress()) as ctx:
                out = refine(config, ctx).recordings[0]
            true = invert(E) @ invert(ref[1]) @ ref[0] @ E
            entry = {
                "pair": pair.name,
                "baseline_m": float(np.linalg.norm((invert(ref[0]) @ ref[1])[:3, 3])),
                "status": _status(out),
            }
            depth = pair.depth_mm.astype(np.float32) * np.float32(1e-3)
            grey = [to_grey(c) for c in pair.rgb]
            for source, poses in (("wheel", wheel), ("refined", out.trajectories["refined"]), ("reference", ref)):
                T = invert(E) @ invert(poses[1]) @ poses[0] @ E
                entry[f"{source}_align_mm"] = (
                    1000 * pair_residual(depth[0], grey[0], depth[1], grey[1], seq.K, T).depth_m
                )
                if source == "reference":
                    continue
                D = invert(true) @ T
                entry[f"{source}_mm"] = 1000 * float(np.linalg.norm(D[:3, 3]))
                entry[f"{source}_deg"] = float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))
            rows.append(entry)
    return rows


def _print(rows: list[dict], wide: list[dict], speed: list[float], load_before: float, load_after: float) -> None:
    print(
        "\nalignment after moving frame i into i+gap (median |depth residual| mm / median |grey residual| x1000) "
        "and RPE vs reference (mm)"
    )
    header = (
        f"{'case':<34}{'gap':>4} | {'wheel':>17} | {'refined':>17} | {'reference':>11} | {'ref/refd':>8} | "
        f"{'RPE wheel':>9} {'RPE ref.':>9} | {'kiss RPE':>8}"
    )
    print(header)
    print("-" * len(header))
    worse, within = [], []
    for row in rows:
        for gap in GAPS:
            key = f"depth_mm_{gap}"
            if key not in row["refined"]:
                continue
            w, r, g = row["wheel"], row["refined"], row["reference"]
            ratio = r[key] / g[key]
            kiss = row.get("kiss_icp", {}).get(f"rpe_mm_{gap}")
            print(
                f"{row['case']:<34}{gap:>4} | {w[key]:7.2f} / {w[f'photo_{gap}']:6.1f} | {r[key]:7.2f} / "
                f"{r[f'photo_{gap}']:6.1f} | {g[key]:5.2f}/{g[f'photo_{gap}']:5.1f} | {ratio:8.2f} | "
                f"{w[f'rpe_mm_{gap}']:9.2f} {r[f'rpe_mm_{gap}']:9.2f} | "
                f"{'-' if kiss is None else f'{kiss:8.2f}':>8}"
            )
            worse.append(r[key] > w[key])
            if gap == 6 and row["case"].endswith("rough"):
                within.append(ratio)
        print(f"{'':<34}     status {row['status']}, kiss-icp {row['kiss_icp_status']}, {row['seconds']:.1f} s")
    print(f"\nrefined aligns worse than wheel in {sum(worse)} of {len(worse)} (case, gap) cells (target 0)")
    if within:
        print(
            f"rough priors, gap 6: refined / reference depth residual {', '.join(f'{v:.2f}' for v in within)} "
            f"(target <= 1.25; worst {max(within):.2f})"
        )
    print(
        "\nwide-baseline pairs, bad prior (10 % scale, 3 deg yaw, 3 cm): relative-pose error vs the reference, and "
        "alignment (median |depth residual| of frame i moved into j)"
    )
    for e in wide:
        print(
            f"  {e['pair']:<28} {e['baseline_m']:.2f} m  wheel {e['wheel_mm']:6.1f} mm {e['wheel_deg']:5.2f} deg  "
            f"refined {e['refined_mm']:6.1f} mm {e['refined_deg']:5.2f} deg  | aligned: wheel "
            f"{e['wheel_align_mm']:5.1f} "
            f"refined {e['refined_align_mm']:5.1f} reference {e['reference_align_mm']:5.1f} mm  {e['status']}"
        )
    if wide:
        ratio = np.median([e["refined_mm"] for e in wide]) / np.median([e["wheel_mm"] for e in wide])
        align = np.median([e["refined_align_mm"] for e in wide]) / np.median([e["wheel_align_mm"] for e in wide])
        better = sum(e["refined_align_mm"] <= e["reference_align_mm"] for e in wide)
        print(
            f"  median refined / wheel: pose error {ratio:.2f} (target <= 0.6), alignment residual {align:.2f}; "
            f"worst pose-error ratio {max(e['refined_mm'] / e['wheel_mm'] for e in wide):.2f}; refined aligns as well "
            f"as or better than the reference poses in {better} of {len(wide)} pairs"
        )
    print(
        f"\nspeed: {min(speed):.1f}-{max(speed):.1f} consecutive pairs/s per case at 640x480 (whole stage, small "
        f"recordings: start-up included); load average {load_before:.1f} before, {load_after:.1f} after"
    )


if __name__ == "__main__":
    sys.exit(main())
