"""Benchmark of ``croptrail refine`` on the simulator's default presets, against its targets.

    .venv/bin/python benchmarks/bench_refine.py [--recordings 4 --duration 12] [--workers 2] [--work DIR]

Simulates (once; cached in --work) and extracts the default ``field`` and ``glasshouse`` recordings
(640x480, 15 fps, default slip), refines them with both cores and prints, per preset:

- median translation RPE over delta_max frames of the relative camera motion (Eq. 1) against ground
  truth, pooled over every pair of every recording, for wheel, refined and kiss-icp; the ratio
  refined / wheel (target: <= 0.3 on field with the realistic sensor nuisances, <= 1 on glasshouse);
- the pixel error this induces in registration: the median reprojection error of each frame's depth
  samples over delta_max frames (refined vs ground-truth motion), and f * RPE / z at the median range;
- the gate's wrong-accept rate: accepted estimates whose error exceeds the prior's (strict, and by > 1 mm);
- pairs/s at 640x480: consecutive frame pairs per wall-clock second of the whole stage (gap edges,
  kiss-icp, fusion, store and report included) with ``--workers`` processes; and, since the machine may
  be shared, the same from the CPU time actually used (workers' CPU spread over the workers, the main
  process's serial), i.e. what otherwise idle cores would give;
- with ``--compare-fusion``: the same RPE for consecutive edges only (chain), i.e. what the gap edges buy.

The machine may be shared: the load average before and after is printed beside the speed.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import numpy as np

from data_schema.store import open_store
from pipeline.context import stage_context
from stages.extract import ExtractConfig
from stages.extract import run as extract
from stages.refine import RefineConfig
from stages.refine import run as refine
from stages.refine.metrics import camera_motions, reprojection_px, rpe
from stages.runtime import NullProgress
from stages.simulate import SimulateConfig
from stages.simulate import run as simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", default=["field", "glasshouse"])
    parser.add_argument("--recordings", type=int, default=4, help="recordings per preset (default preset: 4)")
    parser.add_argument("--duration", type=float, default=12.0, help="seconds per recording (default preset: 12)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--work", default="/tmp/croptrail-bench-refine")
    parser.add_argument("--compare-fusion", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument(
        "--config", default="{}", help='refine settings on top of the defaults, JSON: \'{"icp": {"source_step": 2}}\''
    )
    args = parser.parse_args()
    work = Path(args.work)
    rows = []
    for preset in args.presets:
        raw = _data(work, preset, args)
        rows.append(_bench(work, preset, raw, args))
    print("\n== summary (median translation RPE over delta_max frames, vs ground truth) ==")
    for r in rows:
        target = "<= 0.25" if r["preset"] == "field" else "<= 1.00"
        print(
            f"{r['preset']:>10}: wheel {r['wheel']:.2f} mm, refined {r['refined']:.3f} mm, kiss-icp "
            f"{r['kiss']:.2f} mm, "
            f"refined/wheel {r['ratio']:.3f} (target {target}), {r['px']:.3f} px, wrong accepts "
            f"{100 * r['wrong']:.2f} %, "
            f"{r['pps']:.1f} pairs/s measured at load {r['load']:.1f} (~{r['pps_idle']:.1f} on idle cores; target >= 8)"
        )


def _data(work: Path, preset: str, args: argparse.Namespace) -> Path:
    tag = f"{preset}_{args.recordings}x{args.duration:g}s"
    bags, raw = work / f"bags_{tag}", work / f"{tag}_raw.zarr"
    with stage_context(None, args.workers, progress=NullProgress()) as ctx:
        if not raw.exists():
            if not bags.exists():
                t = time.perf_counter()
                simulate(
                    SimulateConfig(preset=preset, out=str(bags), recordings=args.recordings, duration=args.duration),
                    ctx,
                )
                print(
                    f"[{preset}] simulated {args.recordings} x {args.duration:g} s in {time.perf_counter() - t:.0f} s"
                )
            t = time.perf_counter()
            extract(ExtractConfig(inputs=[str(bags)], out=str(raw)), ctx)
            print(f"[{preset}] extracted in {time.perf_counter() - t:.0f} s")
    return raw


def _bench(work: Path, preset: str, raw: Path, args: argparse.Namespace) -> dict:
    config = RefineConfig(
        raw=str(raw),
        out=str(work / f"{preset}_poses.zarr"),
        report=str(work / f"report_{preset}"),
        **json.loads(args.config),
    )
    load = os.getloadavg()[0]
    cpu0 = _cpu()
    t = time.perf_counter()
    with stage_context(None, args.workers, progress=NullProgress()) as ctx:
        summary = refine(config, ctx)
    wall = time.perf_counter() - t
    cpu_main = _cpu() - cpu0
    cpu_workers = summary.worker_cpu_seconds
    load_after = os.getloadavg()[0]
    # On an idle machine the workers' CPU time spreads over the workers, the main process's does not.
    idle_wall = cpu_main + cpu_workers / args.workers
    gap = config.delta_max
    pooled = {s: _pooled(summary.recordings, s, gap) for s in ("wheel", "refined", "kiss_icp")}
    px, px_simple = _pixels(summary.recordings, gap)
    accepted = sum(o.metrics["gate"]["accepted"] for o in summary.recordings)
    wrong = sum(o.metrics["gate"]["wrong_accepts"] for o in summary.recordings)
    wrong_1mm = sum(o.metrics["gate"]["wrong_accepts_by_more_than_1mm"] for o in summary.recordings)
    edges = sum(len(o.pairs.edges) for o in summary.recordings)
    fallback = sum(
        int((o.pairs.status[(o.pairs.edges[:, 1] - o.pairs.edges[:, 0]) == 1] != 0).sum()) for o in summary.recordings
    )
    pairs = summary.consecutive_pairs
    frames = sum(o.stamp_ns.size for o in summary.recordings)
    kiss = [
        o.kiss.result.status
        if o.kiss.result.status != "ok"
        else ("tracking" if o.kiss.tracking.get("tracking") else "not tracking")
        for o in summary.recordings
        if o.kiss.result
    ]
    print(
        f"\n[{preset}] {len(summary.recordings)} recordings, {frames} frames, {pairs} consecutive pairs + "
        f"{edges - pairs} gap pairs (delta {config.gap_list}), method {config.method}, polish {config.polish}, "
        f"downscale {config.downscale}"
    )
    for source, values in pooled.items():
        if values.size:
            print(
                f"  RPE{gap} {source:>8}: median {1000 * np.median(values):7.3f} mm   mean "
                f"{1000 * values.mean():7.3f} mm   "
                f"p95 {1000 * np.percentile(values, 95):7.3f} mm   (n={values.size})"
            )
        rpe1 = _pooled(summary.recordings, source, 1)
        if rpe1.size:
            print(f"  RPE1 {source:>8}: median {1000 * np.median(rpe1):7.3f} mm")
    ratio = np.median(pooled["refined"]) / np.median(pooled["wheel"])
    target = 0.3 if preset == "field" else 1.0  # <= 0.3 x wheel on field with the realistic nuisances
    print(f"  refined / wheel = {ratio:.4f}  (target <= {target}: {'met' if ratio <= target else 'MISSED'})")
    print(
        f"  registration error over {gap} frames: median {px:.3f} px reprojection (refined vs gt), "
        f"f*RPE/z at the median range = {px_simple:.3f} px; wheel would give "
        f"{_pixels(summary.recordings, gap, 'wheel')[0]:.3f} px"
    )
    print(
        f"  gate: {accepted} accepted, {wrong} worse than the prior ({100 * wrong / max(accepted, 1):.2f} %), "
        f"{wrong_1mm} worse by > 1 mm; {fallback} of {pairs} consecutive pairs fell back; kiss-icp: {kiss}"
    )
    print(
        f"  speed: {wall:.1f} s wall = {pairs / wall:.2f} pairs/s with {args.workers} workers "
        f"(estimation {summary.timings.get('estimate', 0):.1f} s; load average {load:.1f} before, "
        f"{load_after:.1f} after)"
    )
    kiss_cpu = sum(o.kiss.result.cpu_seconds for o in summary.recordings if o.kiss.result)
    print(
        f"  CPU time: main process {cpu_main:.1f} s, workers {cpu_workers - kiss_cpu:.1f} s + kiss-icp "
        f"{kiss_cpu:.1f} s = "
        f"{1000 * (cpu_main + cpu_workers) / pairs:.0f} ms per pair; on {args.workers} otherwise idle cores that is "
        f"~{pairs / idle_wall:.1f} pairs/s"
    )
    row = {
        "preset": preset,
        "wheel": 1000 * np.median(pooled["wheel"]),
        "refined": 1000 * np.median(pooled["refined"]),
        "kiss": 1000 * np.median(pooled["kiss_icp"]) if pooled["kiss_icp"].size else float("nan"),
        "ratio": ratio,
        "px": px,
        "wrong": wrong / max(accepted, 1),
        "pps": pairs / wall,
        "pps_idle": pairs / idle_wall,
        "load": load,
    }
    if args.compare_fusion:
        chain = config.model_copy(
            update={
                "graph": config.graph.model_copy(update={"fusion": "chain"}),
                "kiss_icp": config.kiss_icp.model_copy(update={"enabled": False}),
                "report": None,
                "out": str(work / f"{preset}_poses_chain.zarr"),
            }
        )
        with stage_context(None, args.workers, progress=NullProgress()) as ctx:
            t = time.perf_counter()
            chained = refine(chain, ctx)
            wall_chain = time.perf_counter() - t
        c = _pooled(chained.recordings, "refined", gap)
        print(
            f"  fusion: chain of consecutive estimates only -> RPE{gap} median {1000 * np.median(c):.3f} mm, "
            f"p95 {1000 * np.percentile(c, 95):.3f} mm ({chained.consecutive_pairs / wall_chain:.1f} pairs/s, "
            "no kiss-icp) "
            f"vs pose graph {row['refined']:.3f} mm"
        )
    open_store(config.out, "poses")  # the written store validates
    return row


def _cpu() -> float:
    """User + system CPU seconds of this process (the pool's workers report their own, see RefineSummary)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    return me.ru_utime + me.ru_stime


def _pooled(outputs: list, source: str, gap: int) -> np.ndarray:
    values = [
        rpe(o.trajectories[source], o.trajectories["gt"], o.camera.T_base_camera, gap)[0]
        for o in outputs
        if source in o.trajectories
    ]
    v = np.concatenate(values) if values else np.zeros(0)
    return v[np.isfinite(v)]


def _pixels(outputs: list, gap: int, source: str = "refined") -> tuple[float, float]:
    reprojection, simple = [], []
    for o in outputs:
        E = o.camera.T_base_camera
        est = camera_motions(o.trajectories[source], E, gap)
        ref = camera_motions(o.trajectories["gt"], E, gap)
        for i in range(len(est)):
            if i in o.probes:
                reprojection.append(reprojection_px(o.probes[i], o.camera.K, est[i], ref[i]))
        t_err = rpe(o.trajectories[source], o.trajectories["gt"], E, gap)[0]
        simple.append(o.camera.K[0, 0] * t_err / o.depth_median)
    return float(np.nanmedian(reprojection)), float(np.nanmedian(np.concatenate(simple)))


if __name__ == "__main__":
    main()
