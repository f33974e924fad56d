"""Single-frame outliers of the refined trajectory on a simulated field recording (frames whose pairs fell back).

    .venv/bin/python benchmarks/bench_refine_outliers.py [--width 320 --height 240] [--duration 10] [--work DIR]
        [--raw STORE] [--config JSON] [--workers 1]

Simulates one default ``field`` recording (cached in ``--work``; or refines ``--raw``), refines it with the
params defaults (``--config`` JSON on top) and prints, for wheel and refined against ground truth: the
per-frame max and p95 translation error of the relative camera motion over 1 and ``delta_max`` frames, the
ATE (rmse, max), the largest departure of the refined height from the wheel's (planar odometry: 0), and, GT-free,
the median / p95 / max depth residual (mm) after warping frame i into frame i+gap for every pair at both gaps.
The pair status counts say how many pairs fell back to the prior.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from data_schema.geometry import invert
from data_schema.raw import RawStore
from data_schema.store import read
from stages.refine import RefineConfig
from stages.refine import run as refine
from stages.refine.alignment import pair_residual
from stages.refine.frames import depth_metres, to_grey
from stages.refine.metrics import ate, rpe
from stages.refine.run import RecordingOutput
from stages.runtime import StageContext


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--work", default="/tmp/croptrail-bench-refine-outliers")
    parser.add_argument("--raw", default=None, help="refine this raw store instead of simulating one")
    parser.add_argument("--config", default="{}", help="refine settings on top of the defaults, JSON")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    raw = Path(args.raw) if args.raw else work / f"raw_{args.width}x{args.height}_{args.duration:g}s.zarr"
    if not raw.exists():
        from stages.extract import ExtractConfig
        from stages.extract import run as extract
        from stages.simulate import SimulateConfig
        from stages.simulate import run as simulate

        bags = work / f"bags_{args.width}x{args.height}_{args.duration:g}s"
        simulate(
            SimulateConfig(out=str(bags), recordings=1, duration=args.duration, width=args.width, height=args.height)
        )
        extract(ExtractConfig(inputs=[str(bags)], out=str(raw)))
    config = RefineConfig.model_validate(
        {"raw": str(raw), "out": str(work / "poses.zarr"), "report": None} | json.loads(args.config)
    )
    summary = refine(config, StageContext.inline())
    store = RawStore.open(str(raw))
    figures: dict[str, object] = {}
    for out in summary.recordings:
        figures[out.name] = entry = _measure(out, store, config)
        print(json.dumps({out.name: entry}, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1))
    return 0


def _measure(out: RecordingOutput, store: RawStore, config: RefineConfig) -> dict[str, object]:
    E = out.camera.T_base_camera
    gt = out.trajectories.get("gt")
    status = np.bincount(out.pairs.status, minlength=6).tolist()
    consecutive = (out.pairs.edges[:, 1] - out.pairs.edges[:, 0]) == 1
    entry: dict[str, object] = {
        "frames": int(len(out.stamp_ns)),
        "status_counts(refined,quality,jump,input,failed,pruned)": status,
        "consecutive_fallback": int((consecutive & (out.pairs.status != 0) & (out.pairs.status != 5)).sum()),
        "fusion": out.fusion.message,
    }
    recording = store.recording(out.name)
    gaps = sorted({1, config.delta_max})
    frames = {
        k: (depth_metres(read(recording.depth, k), config), to_grey(read(recording.rgb, k)))
        for k in range(len(out.stamp_ns))
    }
    for name in ("wheel", "refined"):
        poses = out.trajectories[name]
        e: dict[str, object] = {}
        if gt is not None:
            for gap in gaps:
                t_err, _ = rpe(poses, gt, E, gap)
                e[f"rpe{gap}_mm"] = {
                    "median": round(1000 * float(np.nanmedian(t_err)), 2),
                    "p95": round(1000 * float(np.nanpercentile(t_err, 95)), 2),
                    "max": round(1000 * float(np.nanmax(t_err)), 1),
                    "argmax": int(np.nanargmax(t_err)),
                }
            a = ate(poses, gt)
            e["ate_m"] = {"rmse": round(float(a["rmse"] or np.nan), 4), "max": round(float(a["max"] or np.nan), 4)}
        dz = np.abs(poses[:, 2, 3] - out.trajectories["wheel"][:, 2, 3])
        e["max_height_from_wheel_m"] = round(float(dz.max()), 4)
        for gap in gaps:
            residuals = []
            for i in range(len(poses) - gap):
                T = invert(E) @ invert(poses[i + gap]) @ poses[i] @ E
                r = pair_residual(*frames[i], *frames[i + gap], out.camera.K, T, stride=4)
                residuals.append(r.depth_m if np.isfinite(r.depth_m) else 1.0)  # no overlap: counted as 1 m
            v = 1000 * np.asarray(residuals)
            e[f"warp{gap}_depth_mm"] = {
                "median": round(float(np.median(v)), 2),
                "p95": round(float(np.percentile(v, 95)), 2),
                "max": round(float(v.max()), 1),
            }
        entry[name] = e
    return entry


if __name__ == "__main__":
    raise SystemExit(main())
