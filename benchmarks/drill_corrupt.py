"""Corruption drill: random damage to a store's files, counted as found by ``info --verify``.

Each of ``--n`` corruptions overwrites 1-16 random bytes (each byte changed) of one random data file of a tiny
raw store (a shard or an unsharded chunk file; never ``zarr.json``, which store validation guards): in a shard
file, half of the time inside its index, else in its chunk bytes. It then runs
:func:`data_schema.storage.verify.verify_store` and a plain read of the damaged array through
:func:`data_schema.store.read` (what every stage calls), and puts the bytes back. A corruption counts as found
when ``--verify`` names that file and exactly the chunks whose bytes were hit (from the shard's index; the whole
file for damage in the index), nothing else, and the read raises ``CorruptedChunkError`` naming the file.
Target: all of them.

    .venv/bin/python benchmarks/drill_corrupt.py [--n 50] [--seed 0] [--store PATH]
    .venv/bin/python benchmarks/drill_corrupt.py --cost      # write/read MB/s with and without chunk crc32c

Without ``--store`` the drill store is a real one: two simulated field recordings (2.5 s each, 128x96), extracted
(two shards per image array and recording, beside the unsharded pose, stamp and IMU arrays).
"""

from __future__ import annotations

import argparse
import math
import random
import shutil
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import google_crc32c  # zarr's own dependency (its crc32c codec)
import numpy as np
import zarr
from numcodecs import Zstd
from zarr.codecs import Crc32cCodec, ShardingCodec, ZstdCodec

from data_schema.errors import CorruptedChunkError
from data_schema.storage.verify import store_arrays, verify_store
from data_schema.store import open_store, read


@dataclass
class Target:
    """One storage file of an array, with where its chunk bytes end and its index begins."""

    array: str
    file: Path
    key: str
    #: the file's index in the shard grid (the chunk grid for an unsharded array)
    unit: tuple[int, ...]
    #: chunks per shard along each axis; () for an unsharded chunk file
    per_shard: tuple[int, ...]

    @property
    def index_size(self) -> int:
        return 16 * math.prod(self.per_shard) + 4 if self.per_shard else 0

    def chunks_at(self, data: bytes, offset: int, length: int) -> set[tuple[int, ...] | None]:
        """The chunks (global chunk-grid indices) whose bytes overlap ``[offset, offset + length)``; {None} for
        the index, the one chunk of an unsharded file."""
        if not self.per_shard:
            return {self.unit}
        if offset + length > len(data) - self.index_size:
            return {None}
        index = np.frombuffer(data[-self.index_size : -4], "<u8").reshape(*self.per_shard, 2)
        hit: set[tuple[int, ...] | None] = set()
        for local in np.ndindex(*self.per_shard):
            start, size = (int(v) for v in index[local])
            if start != 2**64 - 1 and start < offset + length and offset < start + size:
                hit.add(tuple(u * n + i for u, n, i in zip(self.unit, self.per_shard, local, strict=True)))
        return hit


@dataclass
class Outcome:
    target: Target
    offset: int
    length: int
    in_index: bool
    verify_found: bool
    read_raised: bool
    reported: list[str]


def targets(store_path: Path) -> list[Target]:
    store = open_store(store_path)
    out: list[Target] = []
    for name, array in store_arrays(store):
        codec = array.metadata.codecs[0] if array.metadata.codecs else None  # type: ignore[union-attr]  # v3 only
        per_shard = (
            tuple(s // c for s, c in zip(array.shards, array.chunks, strict=True))
            if isinstance(codec, ShardingCodec) and array.shards
            else ()
        )
        folder = store_path / name / "c"
        for f in sorted(p for p in folder.rglob("*") if p.is_file()) if folder.exists() else []:
            unit = tuple(int(part) for part in f.relative_to(folder).parts)
            out.append(Target(name, f, str(f.relative_to(store_path)), unit, per_shard))
    return out


def corrupt_once(store_path: Path, rng: random.Random) -> Outcome:
    """Damage one random place, verify and read, then restore the file's bytes."""
    pool = targets(store_path)
    target = rng.choice(pool)
    original = target.file.read_bytes()
    size = len(original)
    in_index = target.index_size > 0 and rng.random() < 0.5
    lo, hi = (size - target.index_size, size) if in_index else (0, size - target.index_size)
    length = min(rng.randint(1, 16), hi - lo)
    offset = rng.randint(lo, hi - length)
    damaged = bytearray(original)
    for i in range(offset, offset + length):
        damaged[i] ^= rng.randint(1, 255)  # every byte changed
    target.file.write_bytes(bytes(damaged))
    try:
        store = open_store(store_path)
        report = verify_store(store)
        reported = sorted({c.file for c in report.corrupt})
        expected = target.chunks_at(original, offset, length)
        verify_found = reported == [target.key] and {c.chunk for c in report.corrupt} == expected
        try:
            read(dict(store_arrays(store))[target.array])
        except CorruptedChunkError as exc:
            read_raised = f"(file {target.key})" in str(exc) and str(store_path) in str(exc)
        else:
            read_raised = False
    finally:
        target.file.write_bytes(original)
    return Outcome(target, offset, length, in_index, verify_found, read_raised, reported)


def drill(store_path: Path, n: int, seed: int = 0) -> list[Outcome]:
    """``n`` random corruptions of ``store_path`` (each undone after it is checked)."""
    if not verify_store(open_store(store_path)).ok:
        raise SystemExit(f"{store_path} is corrupted before the drill started")
    rng = random.Random(seed)
    return [corrupt_once(store_path, rng) for _ in range(n)]


def tiny_store(folder: Path) -> Path:
    from stages.extract import ExtractConfig
    from stages.extract import run as extract
    from stages.simulate import SimulateConfig
    from stages.simulate import run as simulate

    bags = folder / "bags"
    simulate(SimulateConfig(out=str(bags), recordings=2, duration=2.5, width=128, height=96, seed=0))
    out = folder / "raw.zarr"
    extract(ExtractConfig(inputs=[str(bags)], out=str(out)))
    return out


# ------------------------------------------------------------------------------------------------ codec cost


def codec_cost(frames: int = 64, repeats: int = 7) -> None:
    """Write and read MB/s of 640x480 RGB (zstd 1) and depth (zstd 3) shards with and without chunk crc32c."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:480, 0:640]
    ramp = (xx + 2 * yy)[None] + np.arange(frames)[:, None, None]
    rgb = ((ramp[..., None] + np.arange(3) * 40) % 256 + rng.integers(0, 12, (frames, 480, 640, 3))).astype(np.uint8)
    depth = (800 + (ramp % 700) + rng.integers(0, 20, (frames, 480, 640))).astype(np.uint16)
    cases = {"rgb": (rgb, 1), "depth": (depth, 3)}
    results: dict[tuple[str, bool], tuple[list[float], list[float]]] = {}
    for _ in range(repeats):
        for crc in (False, True):
            for name, (data, level) in cases.items():
                with tempfile.TemporaryDirectory() as d:
                    group = zarr.open_group(d, mode="w", zarr_format=3)
                    compressors = (ZstdCodec(level=level), Crc32cCodec()) if crc else ZstdCodec(level=level)
                    array = group.create_array(
                        name,
                        shape=data.shape,
                        dtype=data.dtype,
                        chunks=(1, *data.shape[1:]),
                        shards=(32, *data.shape[1:]),
                        compressors=compressors,
                    )
                    start = time.perf_counter()
                    array[...] = data
                    write = time.perf_counter() - start
                    start = time.perf_counter()
                    back = array[...]
                    read_s = time.perf_counter() - start
                    assert np.array_equal(back, data)
                    w, r = results.setdefault((name, crc), ([], []))
                    w.append(data.nbytes / 1e6 / write)
                    r.append(data.nbytes / 1e6 / read_s)
    print(f"{frames} frames of 640x480, shards of 32, {repeats} runs alternating (uncompressed MB/s, best / median):")
    print(f"{'array':6} {'crc32c':6} {'write MB/s':>12} {'read MB/s':>12}")
    for (name, crc), (w, r) in sorted(results.items()):
        print(
            f"{name:6} {'yes' if crc else 'no':6} {max(w):5.0f} / {statistics.median(w):4.0f} "
            f"{max(r):5.0f} / {statistics.median(r):4.0f}"
        )
    # The checksum's own work, apart from the load on the machine: crc32c of each compressed chunk plus the copy
    # that appends it (what zarr's Crc32cCodec does per chunk), against compressing that chunk.
    for name, (data, level) in cases.items():
        zstd = Zstd(level=level)  # numcodecs' Zstd: the compressor behind zarr's ZstdCodec
        start = time.perf_counter()
        compressed = [np.frombuffer(zstd.encode(np.ascontiguousarray(frame)), np.uint8) for frame in data]
        compress = time.perf_counter() - start
        start = time.perf_counter()
        for _ in range(repeats):
            for buf in compressed:
                np.append(buf, np.array([google_crc32c.value(buf)], np.uint32).view(np.uint8))
        checksum = (time.perf_counter() - start) / repeats
        ratio = data.nbytes / sum(len(b) for b in compressed)
        print(
            f"{name}: crc32c + append {checksum / frames * 1e3:.3f} ms per frame, zstd {compress / frames * 1e3:.2f} "
            f"ms per frame ({100 * checksum / compress:.1f} %; compression {ratio:.2f}x, "
            f"google_crc32c implementation {google_crc32c.implementation!r})"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=50, help="how many corruptions")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--store", type=Path, help="drill on a copy of this store instead of a simulated one")
    parser.add_argument("--cost", action="store_true", help="measure the checksums' write/read cost instead")
    args = parser.parse_args()
    if args.cost:
        codec_cost()
        return
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d)
        if args.store is not None:
            store = folder / args.store.name
            shutil.copytree(args.store, store)
        else:
            store = tiny_store(folder)
        start = time.perf_counter()
        outcomes = drill(store, args.n, args.seed)
        seconds = time.perf_counter() - start
    for o in outcomes:
        if not (o.verify_found and o.read_raised):
            print(f"MISSED {o.target.key} bytes {o.offset}+{o.length} (index: {o.in_index}) reported {o.reported}")
    found = sum(o.verify_found for o in outcomes)
    raised = sum(o.read_raised for o in outcomes)
    in_index = sum(o.in_index for o in outcomes)
    files = len({o.target.key for o in outcomes})
    print(
        f"{len(outcomes)} corruptions ({in_index} in a shard index, {len(outcomes) - in_index} in chunk bytes, "
        f"{files} distinct files) in {seconds:.1f} s: --verify found {found}/{len(outcomes)}, "
        f"a read raised CorruptedChunkError naming the file for {raised}/{len(outcomes)}"
    )


if __name__ == "__main__":
    main()
