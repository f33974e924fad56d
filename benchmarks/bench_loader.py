"""DataLoader throughput of the training Dataset at the paper's size: samples/s at 640x480, N = 5, with Δ.

The ST-Atte training Dataset (``stages.train.data.make_dataset``: RGB read and resize, label, Δ and z_j read,
decoded and resized by ``ToNetworkSize``) read from local raw / sequences / registration stores, cache off (the
paper-scale case: the data set does not fit the cache), batch 4, with 0, 1 and 2 loader worker processes. The
first batch is not timed (worker start-up, store opening). Then a profile of one item in this process: where
``__getitem__`` spends its time, and the size of what a worker ships to the training process.

Stores: ``--stores DIR`` holding raw.zarr, sequences.zarr, registration.zarr; a folder without them gets a small
simulated field set built there at 640x480 (3 recordings x 4 s, one per split: simulate, extract, refine,
sequences, register), kept for the next run. Without ``--stores`` the set is built in a temporary folder.

    .venv/bin/python benchmarks/bench_loader.py [--stores /tmp/loader-stores] [--workers 0 1 2] [--samples 48]
"""

from __future__ import annotations

import argparse
import os
import pickle
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from stages.train.config import TrainConfig
from stages.train.data import check_inputs, make_dataset

SIZE = (640, 480)


def build_stores(base: Path, recordings: int = 3, duration: float = 4.0) -> Path:
    """A small simulated field data set at 640x480 in ``base`` with the project's own stage functions."""
    from concurrent.futures import ProcessPoolExecutor

    from stages.extract import ExtractConfig
    from stages.extract import run as extract
    from stages.refine import RefineConfig
    from stages.refine import run as refine
    from stages.register import RegisterConfig
    from stages.register import run as register
    from stages.runtime import NullProgress, StageContext
    from stages.sequences import SequencesConfig
    from stages.sequences import run as sequences
    from stages.simulate import SimulateConfig
    from stages.simulate import run as simulate

    print(f"building a small simulated field set in {base} ({recordings} x {duration:g} s, 640x480) ...", flush=True)
    start = time.perf_counter()
    simulate(SimulateConfig(out=str(base / "bags"), recordings=recordings, duration=duration))
    extract(ExtractConfig(inputs=[str(base / "bags")], out=str(base / "raw.zarr")))
    with ProcessPoolExecutor(2) as pool:
        refine(
            RefineConfig(raw=str(base / "raw.zarr"), out=str(base / "poses.zarr"), report=None),
            StageContext(pool, NullProgress(), workers=2),
        )
    sequences(
        SequencesConfig.model_validate(
            {
                "raw": str(base / "raw.zarr"),
                "out": str(base / "sequences.zarr"),
                "splits": {"by": "recording", "counts": {"train": "rest", "val": 1, "eval": 1}},
            }
        ),
    )
    with ProcessPoolExecutor(2) as pool:
        register(
            RegisterConfig(
                raw=str(base / "raw.zarr"),
                poses=str(base / "poses.zarr"),
                sequences=str(base / "sequences.zarr"),
                out=str(base / "registration.zarr"),
                sources=["refined"],
            ),
            StageContext(pool, NullProgress(), workers=2),
        )
    print(f"built in {time.perf_counter() - start:.0f} s", flush=True)
    return base


def config_for(stores: Path, model: str = "st-atte") -> TrainConfig:
    return TrainConfig(
        model=model,
        spacing="random",
        odometry="refined",
        raw=str(stores / "raw.zarr"),
        sequences=str(stores / "sequences.zarr"),
        registration=str(stores / "registration.zarr"),
        size=SIZE,
        batch_size=4,
        cache=False,
    )  # type: ignore[arg-type]


class Repeat(torch.utils.data.Dataset[dict[str, Any]]):
    """``count`` items cycling over ``dataset`` (a small store gives enough items to time; nothing is cached)."""

    def __init__(self, dataset: Any, count: int):
        self.dataset, self.count = dataset, count

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> dict[str, Any]:
        item: dict[str, Any] = self.dataset[index % len(self.dataset)]
        return item


def loader_rate(dataset: Any, workers: int, samples: int, batch: int) -> float:
    loader = DataLoader(Repeat(dataset, samples + batch), batch_size=batch, num_workers=workers)
    iterator = iter(loader)
    next(iterator)  # worker start-up and store opening
    start = time.perf_counter()
    n = sum(len(b["label"]) for b in iterator)
    return n / (time.perf_counter() - start)


def profile_item(dataset: Any, count: int) -> None:
    """ms per piece of one ``__getitem__`` (in this process), and the bytes one item ships."""
    from data_schema import dataset as ds_module
    from models.trained import inputs as inputs_module

    spent: dict[str, list[float]] = {}

    def timed(name: str, fn: Any) -> Any:
        def inner(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            out = fn(*args, **kwargs)
            spent.setdefault(name, []).append(time.perf_counter() - start)
            return out

        return inner

    originals = (ds_module.read_many, ds_module.F.interpolate, inputs_module.resize_shift)
    ds_module.read_many = timed("read RGB + label (zarr, decode)", originals[0])
    ds_module.F.interpolate = timed("RGB resize", originals[1])  # type: ignore[attr-defined]
    inputs_module.resize_shift = timed("Δ resize", originals[2])
    group = None
    try:
        totals = []
        for k in range(count):
            start = time.perf_counter()
            item = dataset[k % len(dataset)]
            totals.append(time.perf_counter() - start)
            if group is None and dataset._reg is not None:
                group = dataset._reg
        if group is not None:
            reads = []
            for k in range(count):
                start = time.perf_counter()
                group.read_pairs(int(dataset.indices[k % len(dataset)]))
                reads.append(time.perf_counter() - start)
            spent["read Δ + z_j (zarr, decode)"] = reads
    finally:
        ds_module.read_many, ds_module.F.interpolate, inputs_module.resize_shift = originals  # type: ignore[attr-defined]
    print(f"\none item in this process (ms, median of {count}):")
    for name, values in spent.items():
        print(f"  {name:32s} {1000 * statistics.median(values):7.1f}")
    print(f"  {'__getitem__ total':32s} {1000 * statistics.median(totals):7.1f}")
    sizes = {k: v.numel() * v.element_size() for k, v in item.items() if isinstance(v, torch.Tensor)}
    print("  item tensors: " + ", ".join(f"{k} {v / 2**20:.1f} MiB" for k, v in sizes.items()))
    start = time.perf_counter()
    blob = pickle.dumps({k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in item.items()})
    pickle.loads(blob)
    print(f"  pickle round trip of the item (numpy): {1000 * (time.perf_counter() - start):.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stores", type=Path, help="folder with raw.zarr, sequences.zarr, registration.zarr")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--samples", type=int, default=48, help="samples timed per measurement")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--batch", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="bench-loader-") as tmp:
        stores = args.stores or Path(tmp)
        stores.mkdir(parents=True, exist_ok=True)
        if not (stores / "registration.zarr").exists():
            build_stores(stores)
        config = config_for(stores)
        dataset = make_dataset(check_inputs(config), config, "train")
        print(
            f"stores: {stores}; ST-Atte training Dataset, {len(dataset)} distinct samples, {SIZE[0]}x{SIZE[1]}, "
            f"N = 5, with Δ, cache off, batch {args.batch}; {os.cpu_count()} CPUs, load {os.getloadavg()}"
        )
        rates: dict[int, list[float]] = {w: [] for w in args.workers}
        for _ in range(args.rounds):
            for workers in args.workers:
                rates[workers].append(loader_rate(dataset, workers, args.samples, args.batch))
        print(f"\n{'workers':>7s} {'samples/s (best)':>18s}")
        for workers, values in rates.items():
            print(f"{workers:7d} {statistics.median(values):9.1f} ({max(values):5.1f})")
        print("target: >= 15 samples/s with 2 workers")
        profile_item(dataset, 8)
        print(f"load: {os.getloadavg()}; numpy {np.__version__}, torch {torch.__version__}")


if __name__ == "__main__":
    main()
