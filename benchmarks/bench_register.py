"""Registration speed: Δ pairs/s, warp forward+backward, `croptrail register` end to end, cache vs on the fly.

Everything is measured in this one run on simulated 640x480 field frames (simulator -> extract ->
sequences -> poses from the recording's own wheel / ground-truth poses), so the figures are
comparable with each other on any machine. Timings are the median of several repeats (best in
brackets); on a shared machine, compare within one run only. Target: Δ >= 100 pairs/s at
640x480 on the CPU.

    .venv/bin/python benchmarks/bench_register.py [--seconds 4] [--repeats 7]
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
import zarr

from data_schema import create_store, open_store
from data_schema.provenance import EXTRACT_RUN_KEY, raw_fingerprint
from data_schema.registration import read_pairs
from models.registration import compute_shift, relative_camera_motion, resize_shift, splat_index, warp, warp_with_index
from stages.extract import ExtractConfig
from stages.extract import run as extract
from stages.register import RegisterConfig
from stages.register import run as register
from stages.runtime import NullProgress, StageContext
from stages.sequences import SequencesConfig, SplitConfig
from stages.sequences import run as draw_sequences
from stages.simulate import SimulateConfig
from stages.simulate import run as simulate


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median, best) seconds of ``fn`` after one warm-up call."""
    fn()
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - start)
    return statistics.median(runs), min(runs)


def write_poses(raw_path: Path, out: Path) -> None:
    """poses.zarr from the raw store's wheel and ground-truth poses (refined = ground truth)."""
    raw = open_store(raw_path, kind="raw")
    with create_store(out, "poses", provenance={EXTRACT_RUN_KEY: raw_fingerprint(raw)}) as writer:
        for name, g in raw.groups.items():
            group = writer.group(name, attrs={"T_base_camera": g.attrs["T_base_camera"]})
            n = g["stamp_ns"].shape[0]
            writer.write_array(group, "stamp_ns", g["stamp_ns"][:])
            writer.write_array(group, "wheel", g["wheel_pose"][:])
            writer.write_array(group, "refined", g["gt_pose"][:])
            writer.write_array(group, "gt", g["gt_pose"][:])
            for k, v in {
                "source": np.arange(n - 1),
                "target": np.arange(1, n),
                "fitness": np.ones(n - 1),
                "rmse": np.zeros(n - 1),
                "status": np.zeros(n - 1),
            }.items():
                writer.write_array(group, f"pair/{k}", v)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="length of the simulated recording (15 fps)")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    threads = torch.get_num_threads()
    print(f"torch {torch.__version__}, {threads} CPU thread(s) by default, CUDA: {torch.cuda.is_available()}")
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        t0 = time.perf_counter()
        simulate(
            SimulateConfig(out=str(base / "bags"), recordings=1, duration=args.seconds),
        )
        extract(ExtractConfig(inputs=[str(base / "bags")], out=str(base / "raw.zarr")))
        write_poses(base / "raw.zarr", base / "poses.zarr")
        draw_sequences(
            SequencesConfig(
                raw=str(base / "raw.zarr"),
                out=str(base / "sequences.zarr"),
                splits=SplitConfig(counts={"train": "rest", "val": 0, "eval": 0}),
            )
        )
        print(
            f"data: simulated {args.seconds:.0f} s of 640x480 field frames, extracted "
            f"({time.perf_counter() - t0:.0f} s)\n"
        )
        raw = zarr.open_group(str(base / "raw.zarr"), mode="r")
        name = next(iter(raw.group_keys()))
        g = raw[name]
        depth = torch.from_numpy(g["depth"][:9].astype(np.float32) / 1000)
        poses = torch.from_numpy(g["gt_pose"][:9])
        E, K = (
            torch.tensor(g.attrs["T_base_camera"], dtype=torch.float64),
            torch.tensor(g.attrs["K"], dtype=torch.float64),
        )
        T = relative_camera_motion(E, poses[:8], poses[1:9])

        print("== Δ (compute_shift), 640x480, real simulator depth, ground-truth motion")
        for n_threads in sorted({1, threads}):
            torch.set_num_threads(n_threads)
            for batch in (1, 8):
                med, best = timed(lambda b=batch: compute_shift(depth[:b], T[:b], K), args.repeats)
                print(
                    f"  CPU {n_threads} thread(s), batch {batch}: {batch / med:7.1f} pairs/s  (best "
                    f"{batch / best:7.1f})"
                )
        torch.set_num_threads(threads)
        if torch.cuda.is_available():
            dc, Tc, Kc = depth[:8].cuda(), T[:8].cuda(), K.cuda()

            def on_gpu() -> None:
                compute_shift(dc, Tc, Kc)
                torch.cuda.synchronize()

            med, best = timed(on_gpu, args.repeats)
            print(f"  CUDA batch 8: {8 / med:9.1f} pairs/s  (best {8 / best:9.1f})")

        print("\n== warp of features [4, 64, 120, 160] by 640x480 Δ (resize + z-buffer + gather), forward + backward")
        shift, z = compute_shift(depth[:4], T[:4], K)
        for n_threads in sorted({1, threads}):
            torch.set_num_threads(n_threads)
            features = torch.randn(4, 64, 120, 160, requires_grad=True)

            def forward_backward(features: torch.Tensor = features) -> None:
                warp(features, shift, z).sum().backward()

            f_med, f_best = timed(lambda f=features: warp(f, shift, z), args.repeats)
            fb_med, fb_best = timed(forward_backward, args.repeats)
            index = splat_index(*resize_shift(shift, z, (120, 160)))
            g_med, _ = timed(lambda f=features, i=index: warp_with_index(f, *i), args.repeats)
            print(
                f"  CPU {n_threads} thread(s): forward {1e3 * f_med:6.1f} ms, forward+backward {1e3 * fb_med:6.1f} ms "
                f"(best {1e3 * fb_best:.1f}); with the resize+z-buffer reused (ShiftField): forward "
                f"{1e3 * g_med:.1f} ms"
            )
        torch.set_num_threads(threads)

        print("\n== croptrail register end to end (read depth, Δ, fixed-point encode, zstd, sharded atomic write)")
        for workers in (1, 2):
            cfg = RegisterConfig(
                raw=str(base / "raw.zarr"),
                poses=str(base / "poses.zarr"),
                sequences=str(base / "sequences.zarr"),
                out=str(base / f"reg{workers}.zarr"),
                sources=["wheel", "gt"],
            )
            start = time.perf_counter()
            if workers == 1:
                summary = register(cfg)
            else:
                with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("forkserver")) as pool:
                    summary = register(cfg, StageContext(pool, NullProgress(), workers=workers))
            wall = time.perf_counter() - start
            print(
                f"  {workers} worker(s): {summary.pairs / wall:6.1f} pairs (registered frames)/s "
                f"({summary.pairs} pairs in {wall:.1f} s{', incl. worker start-up' if workers > 1 else ''})"
            )
        size = sum(f.stat().st_size for f in (base / "reg1.zarr").rglob("*") if f.is_file())
        print(f"  store: {size / 1e6:.0f} MB for {summary.pairs} pairs ({size / summary.pairs / 1e3:.0f} kB per pair)")

        print("\n== one sample's 4 pairs for training: from the cache vs computed on the fly (both from zarr, CPU)")
        reg = open_store(base / "reg1.zarr").group("gt/random")
        seq_frames = reg["frames"][:]
        gt = torch.from_numpy(g["gt_pose"][:])
        rng = np.random.default_rng(0)
        picks = iter(rng.integers(0, len(seq_frames), 10_000))

        def from_cache() -> None:
            s, d = read_pairs(reg, int(next(picks)))
            torch.from_numpy(s), torch.from_numpy(d)

        def on_the_fly() -> None:
            f = seq_frames[int(next(picks))]
            frames = np.sort(np.unique(f))
            block = g["depth"][int(frames[0]) : int(frames[-1]) + 1]
            d = torch.from_numpy(block[f[:-1] - frames[0]].astype(np.float32) / 1000)
            compute_shift(d, relative_camera_motion(E, gt[f[:-1]], gt[f[1:]]), K)

        for label, fn in (("cache (read + decode)", from_cache), ("on the fly (read depth + Δ)", on_the_fly)):
            med, best = timed(fn, args.repeats * 3)
            print(f"  {label:28s}: {1e3 * med / 4:6.2f} ms per pair  (best {1e3 * best / 4:.2f})")
    print(f"\ntarget Δ >= 100 pairs/s at 640x480 on the CPU: see the first block (python {sys.version.split()[0]})")


if __name__ == "__main__":
    main()
