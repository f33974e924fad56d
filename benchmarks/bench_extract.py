"""Extraction speed: RGB-D frames/s from an uncompressed 640x480 ROS1 bag, beside the bare rosbags rate.

Both figures are measured in this one run on the same bag (written by the simulator first), so their
ratio is meaningful on any machine. Target: >= 60 frames/s for `croptrail extract`.

    .venv/bin/python benchmarks/bench_extract.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rosbags.highlevel import AnyReader

from stages.extract import ExtractConfig
from stages.extract import run as extract
from stages.simulate import SimulateConfig
from stages.simulate import run as simulate

COLOUR, DEPTH = "/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw"


def bare_rosbags_rate(bag: Path) -> tuple[int, float]:
    """Read + deserialise every colour and depth message, nothing else: the floor of any extractor."""
    start = time.perf_counter()
    pairs = 0
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic in (COLOUR, DEPTH)]
        for conn, _, raw in reader.messages(connections=conns):
            reader.deserialize(raw, conn.msgtype)
            pairs += conn.topic == COLOUR
    return pairs, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the benchmark recording")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bags = Path(tmp) / "bags"
        simulate(SimulateConfig(out=str(bags), recordings=1, duration=args.seconds))
        bag = next(bags.glob("*.bag"))
        print(f"bag: {bag.name}, {bag.stat().st_size / 1e6:.0f} MB, 640x480 rgb8 + 16UC1, uncompressed ROS1")
        bare_rosbags_rate(bag)  # warm the page cache so both runs read from memory
        pairs, bare_s = bare_rosbags_rate(bag)
        start = time.perf_counter()
        summary = extract(ExtractConfig(inputs=[str(bag)], out=f"{tmp}/raw.zarr"))[0]
        extract_s = time.perf_counter() - start
    print(f"rosbags read+deserialize : {pairs / bare_s:8.1f} RGB-D pairs/s ({pairs} pairs in {bare_s:.2f} s)")
    print(
        f"croptrail extract (1 bag): {summary.frames / extract_s:8.1f} frames/s ({summary.frames} frames in "
        f"{extract_s:.2f} s,"
        f" one process, incl. decode, sync, zstd + sharded zarr write)"
    )
    print(f"ratio extract / bare     : {(summary.frames / extract_s) / (pairs / bare_s):8.3f}")
    print(f"target >= 60 frames/s    : {'met' if summary.frames / extract_s >= 60 else 'NOT met'}")


if __name__ == "__main__":
    main()
