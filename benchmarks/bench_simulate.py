"""Simulator speed: field frames/s at 640x480 including rendering, sensor models and ROS1 bag writing.

Uses both cores the way `croptrail simulate` does (one recording per worker process). Target:
>= 10 frames/s.

    .venv/bin/python benchmarks/bench_simulate.py [--seconds 6] [--preset field]
"""

from __future__ import annotations

import argparse
import tempfile
import time

from pipeline.context import stage_context
from pipeline.executor import default_workers
from stages.runtime import NullProgress
from stages.simulate import SimulateConfig
from stages.simulate import run as simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0, help="length of each recording")
    parser.add_argument("--preset", default="field")
    args = parser.parse_args()
    workers = default_workers()
    with tempfile.TemporaryDirectory() as tmp:
        config = SimulateConfig(preset=args.preset, out=f"{tmp}/bags", recordings=workers, duration=args.seconds)
        start = time.perf_counter()
        with stage_context(workers=workers, progress=NullProgress()) as ctx:
            summary = simulate(config, ctx)
        elapsed = time.perf_counter() - start
    frames = sum(r.frames for r in summary.recordings)
    print(
        f"{args.preset} 640x480: {frames} frames in {elapsed:.1f} s with {workers} worker(s) "
        f"(incl. process start-up and scene building)"
    )
    print(
        f"simulate throughput: {frames / elapsed:.1f} frames/s  (target >= 10: "
        f"{'met' if frames / elapsed >= 10 else 'NOT met'})"
    )


if __name__ == "__main__":
    main()
