"""Training speed on this CPU: step time per batch of UNet vs ST-Atte (and the others) at the default size, and the
DataLoader's samples/s reading from the stores.

The step is forward + weighted cross-entropy on the last frame + backward + Adam, on real batches (held in
memory, so it measures compute only), at the CPU default of ``croptrail train`` (width 1/16, 128x96 input,
batch 4, N = 5). Models are timed in interleaved rounds and the median (best in brackets) is printed, because
this machine is shared: compare figures of one run only. The DataLoader part reads the first ``--samples``
samples of the training split from the stores (RGB read and resize, Δ decode and resize) with 0 and 2 worker
processes.

Stores: ``--stores DIR`` holding raw.zarr, sequences.zarr, registration.zarr (e.g. data/field, the default
pipeline's); without it, a small simulated field set (2 recordings x 4 s, 640x480) is built in a temporary folder.

    .venv/bin/python benchmarks/bench_train.py [--stores data/field] [--models unet st-atte] [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from stages.train.config import TrainConfig
from stages.train.data import check_inputs, make_dataset
from stages.train.experiments import is_registered
from stages.train.module import SegmentationTask

DEFAULT_MODELS = ["unet", "deeplabv3", "t-gru", "st-gru", "t-atte", "st-atte"]


def build_stores(base: Path) -> Path:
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

    print(
        f"building a small simulated field data set in {base} (simulate, extract, refine, sequences, register) ...",
        flush=True,
    )
    simulate(SimulateConfig(out=str(base / "bags"), recordings=3, duration=4.0))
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
                "splits": {"by": "recording", "fractions": {"train": 1 / 3, "val": 1 / 3, "eval": 1 / 3}},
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
    return base


def config_for(stores: Path, model: str, args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        model=model,
        spacing="random",
        odometry="refined",
        raw=str(stores / "raw.zarr"),
        sequences=str(stores / "sequences.zarr"),
        registration=str(stores / "registration.zarr"),
        width=args.width,
        size=tuple(args.size),
        batch_size=args.batch,
    )  # type: ignore[arg-type]


def step_times(stores: Path, args: argparse.Namespace) -> dict[str, list[float]]:
    """Seconds per training step for every model, in interleaved rounds."""
    setups = {}
    for model in args.models:
        config = config_for(stores, model, args)
        inputs = check_inputs(config)
        dataset = make_dataset(inputs, config, "train")
        batches = list(DataLoader(dataset, batch_size=args.batch, shuffle=False))[: args.steps]
        torch.manual_seed(0)
        task = SegmentationTask(
            model, inputs.num_classes, "field", args.width, inputs.class_names, inputs.weights, inputs.frequencies
        ).train()
        setups[model] = (task, torch.optim.Adam(task.parameters(), 1e-3), batches)
    times: dict[str, list[float]] = {m: [] for m in args.models}
    for _ in range(args.rounds):
        for model, (task, optimiser, batches) in setups.items():
            for k, batch in enumerate(batches):
                start = time.perf_counter()
                loss = task.criterion(task._logits(batch), batch["label"])
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                optimiser.step()
                if k > 0:  # the first step of a round warms caches up
                    times[model].append(time.perf_counter() - start)
    return times


def loader_rate(stores: Path, model: str, workers: int, args: argparse.Namespace) -> tuple[float, int]:
    config = config_for(stores, model, args)
    dataset = make_dataset(check_inputs(config), config, "train")
    n = min(len(dataset), args.samples)
    subset = torch.utils.data.Subset(dataset, range(n))
    loader = DataLoader(subset, batch_size=args.batch, num_workers=workers)
    start = time.perf_counter()
    for _ in loader:
        pass
    return n / (time.perf_counter() - start), n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stores", type=Path, help="folder with raw.zarr, sequences.zarr, registration.zarr")
    parser.add_argument("--models", nargs="+", default=DEFAULT_MODELS, choices=DEFAULT_MODELS)
    parser.add_argument("--width", type=float, default=1 / 16)
    parser.add_argument("--size", type=int, nargs=2, default=[128, 96], metavar=("W", "H"))
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--steps", type=int, default=6, help="batches per model per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--samples", type=int, default=48, help="samples read per DataLoader measurement")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        stores = args.stores or build_stores(Path(tmp))
        print(
            f"stores: {stores}; width {args.width:g}, input {args.size[0]}x{args.size[1]}, batch {args.batch}, "
            f"N = 5, {args.threads} torch thread(s)"
        )
        times = step_times(stores, args)
        base = statistics.median(times["unet"]) if "unet" in times else None
        print(f"\n{'model':10s} {'ms / batch (best)':>18s} {'samples/s':>10s} {'x UNet':>7s}")
        for model, values in times.items():
            med, best = statistics.median(values), min(values)
            ratio = f"{med / base:7.2f}" if base else "      -"
            print(f"{model:10s} {1000 * med:10.0f} ({1000 * best:4.0f}) {args.batch / med:10.1f} {ratio}")
        if "unet" in times and "st-atte" in times:
            ratio = statistics.median(times["st-atte"]) / statistics.median(times["unet"])
            print(f"\nST-Atte / UNet step time: {ratio:.2f}x (5 frames with fusion and registration vs 1 frame)")
        print(f"\n{'DataLoader (train split)':32s} {'workers':>7s} {'samples/s':>10s}")
        for model in ("unet", "t-atte", "st-atte"):
            what = {"unet": "last frame only", "t-atte": "5 frames", "st-atte": "5 frames + Δ"}[model]
            for workers in (0, 2):
                rate, n = loader_rate(stores, model, workers, args)
                print(
                    f"{model + ' (' + what + ')':32s} {workers:7d} {rate:10.1f}   ({n} "
                    f"samples{', registered' if is_registered(model) else ''})"
                )


if __name__ == "__main__":
    main()
