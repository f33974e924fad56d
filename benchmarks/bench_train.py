"""Training step time on this CPU: UNet vs the recurrent models, the batched sequence forward vs the per-frame one,
and where a recurrent step's time goes.

A step is forward + the weighted cross-entropy on the last frame + backward + Adam, on batches held in memory
(random frames and labels, Δ a smooth few-pixel motion with an invalid band, z_j around 1 m: the step's cost does
not depend on the values), so it measures compute only; the DataLoader is ``benchmarks/bench_loader.py``. Every
configuration is timed in interleaved rounds (each round runs every configuration's steps once, in turn) and the
median is printed with the best in brackets, because this machine is shared: compare figures of one run only.

Sizes: the CPU default of params.yaml ``train`` (width 1/16, 96x64, batch 4, N = 5, 1 thread) and width 1/4 at
128x96. For each: UNet's step, each recurrent model's step with the sequence forward (``new``) and with the
reference per-frame forward (``old``, :meth:`models.recurrent.RecurrentSegmenter._forward_per_frame`), their ratios
to UNet, and a profile of one recurrent step (forward pieces timed by module hooks: encoder + bottleneck, each
decoder level, the fusion cells, the warp, the tail; backward + Adam as the rest of the step). ``--options``
also times the params switches (channels_last, torch.compile, bf16 autocast) on UNet and ST-Atte at the default
size. The forward FLOPs (torch's FlopCounterMode) show how much of a ratio is arithmetic rather than overhead.

    .venv/bin/python benchmarks/bench_train.py [--rounds 5] [--sizes default large] [--options]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import nn

import models.recurrent as recurrent
import models.registration as registration
from models.losses import WeightedCrossEntropy
from models.recurrent import RecurrentSegmenter, build_model
from models.registration import ShiftField

RECURRENT = ["t-gru", "st-gru", "t-atte", "st-atte"]
SIZES = {  # name -> (width multiplier, W, H, steps per round)
    "default": (1 / 16, 96, 64, 6),
    "large": (1 / 4, 128, 96, 2),
}
K, N = 3, 5


def make_batch(batch: int, width: int, height: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    frames = torch.rand(batch, N, 3, height, width, generator=g)
    shift = torch.empty(batch, N - 1, height, width, 2)
    shift[..., 0] = 3.0 + 0.3 * torch.randn(batch, N - 1, height, width, generator=g)
    shift[..., 1] = 1.0 + 0.3 * torch.randn(batch, N - 1, height, width, generator=g)
    shift[:, :, : height // 10] = float("nan")  # rows without depth
    depth = 0.8 + 0.4 * torch.rand(batch, N - 1, height, width, generator=g)
    label = torch.randint(0, K, (batch, height, width), generator=g)
    return {"frames": frames, "shift": shift, "target_depth": depth, "label": label}


class Setup:
    """One timed configuration: a model in training mode, its optimiser and how its logits are computed."""

    def __init__(
        self, name: str, width: float, old: bool = False, wrap: Callable[[nn.Module], nn.Module] | None = None
    ):
        torch.manual_seed(0)
        self.name = name
        self.model = build_model(name, K, "field", width).train()
        self.network = wrap(self.model) if wrap else self.model
        self.old = old
        self.optimiser = torch.optim.Adam(self.model.parameters(), 1e-3)
        self.criterion = WeightedCrossEntropy([1.0, 2.0, 4.0])
        self.context: Callable[[], contextlib.AbstractContextManager[Any]] = contextlib.nullcontext
        self.first_step = float("nan")  # seconds of the very first step (torch.compile compiles there)

    def logits(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        frames = batch["frames"]
        if not isinstance(self.model, RecurrentSegmenter):
            out: torch.Tensor = self.network(frames[:, -1])
            return out
        if self.old:
            return self.model._forward_per_frame(frames, batch["shift"], batch["target_depth"])
        out = self.network(frames, batch["shift"], batch["target_depth"])
        return out

    def step(self, batch: dict[str, torch.Tensor]) -> None:
        with self.context():
            loss = self.criterion(self.logits(batch).float(), batch["label"])
        self.optimiser.zero_grad(set_to_none=True)
        loss.backward()
        self.optimiser.step()


def interleaved(
    setups: dict[str, Setup], batches: list[dict[str, torch.Tensor]], rounds: int
) -> dict[str, list[float]]:
    """Seconds per step of every setup, in interleaved rounds (the first step of each round is a warm-up)."""
    times: dict[str, list[float]] = {key: [] for key in setups}
    for r in range(rounds):
        for key, setup in setups.items():
            for k, batch in enumerate(batches):
                start = time.perf_counter()
                setup.step(batch)
                if k > 0:
                    times[key].append(time.perf_counter() - start)
                elif r == 0:
                    setup.first_step = time.perf_counter() - start
    return times


# ---------------------------------------------------------------------------------------------------- profile
@contextlib.contextmanager
def piece_timer(model: RecurrentSegmenter) -> Iterator[dict[str, list[float]]]:
    """Seconds spent per forward piece (module hooks and wrapped warp functions) while the block runs."""
    spent: dict[str, list[float]] = defaultdict(list)
    handles = []
    backbone = model.backbone
    pieces: dict[str, nn.Module] = {}
    for k, block in enumerate(backbone.encoder):  # type: ignore[union-attr]
        pieces[f"encoder {k}"] = block
    pieces["bottleneck"] = backbone.bottleneck  # type: ignore[union-attr]
    for k, level in enumerate(("F3", "F2", "F1")):
        pieces[f"decoder {level}"] = backbone.decoder[k]  # type: ignore[union-attr,index]
    pieces["decoder F0 (head0)"] = backbone.head0  # type: ignore[union-attr]
    pieces["head"] = backbone.head  # type: ignore[union-attr]
    for level, cell in model.cells.items():
        pieces[f"cell {level}"] = cell
    for name, module in pieces.items():
        started: list[float] = []

        def pre(_m: nn.Module, _i: Any, started: list[float] = started) -> None:
            started.append(time.perf_counter())

        def post(_m: nn.Module, _i: Any, _o: Any, name: str = name, started: list[float] = started) -> None:
            spent[name].append(time.perf_counter() - started.pop())

        handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
    originals = (recurrent.warp_with_index, registration.warp_with_index, ShiftField.index)

    def timed(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def inner(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            out = fn(*args, **kwargs)
            spent[name].append(time.perf_counter() - start)
            return out

        return inner

    recurrent.warp_with_index = timed("warp (gather)", originals[0])
    registration.warp_with_index = timed("warp (gather)", originals[1])
    ShiftField.index = timed("warp (resize + z-buffer)", originals[2])  # type: ignore[method-assign]
    try:
        yield spent
    finally:
        for handle in handles:
            handle.remove()
        recurrent.warp_with_index, registration.warp_with_index, ShiftField.index = originals  # type: ignore[method-assign]


def profile(setup: Setup, batches: list[dict[str, torch.Tensor]], rounds: int) -> tuple[dict[str, float], float, float]:
    """Median ms per step of every forward piece, of the whole forward, and of the whole step."""
    model = setup.model
    assert isinstance(model, RecurrentSegmenter)
    per_piece: dict[str, list[float]] = defaultdict(list)
    forwards, steps = [], []
    for _ in range(rounds):
        for batch in batches[1:]:
            with piece_timer(model) as spent:
                start = time.perf_counter()
                loss = setup.criterion(setup.logits(batch), batch["label"])
                forward = time.perf_counter() - start
            setup.optimiser.zero_grad(set_to_none=True)
            loss.backward()
            setup.optimiser.step()
            steps.append(time.perf_counter() - start)
            forwards.append(forward)
            for name in set(spent) | set(per_piece):
                per_piece[name].append(sum(spent.get(name, [])))
    return (
        {name: 1000 * statistics.median(v) for name, v in per_piece.items()},
        1000 * statistics.median(forwards),
        1000 * statistics.median(steps),
    )


def print_profile(name: str, setups: dict[str, Setup], batches: list[dict[str, torch.Tensor]], rounds: int) -> None:
    new, old = setups[f"{name} new"], setups[f"{name} old"]
    (p_new, f_new, s_new), (p_old, f_old, s_old) = profile(new, batches, rounds), profile(old, batches, rounds)
    print(f"\nprofile of one {name} step (ms, median; pieces timed by hooks, each summed over its calls)")
    print(f"  {'piece':26s} {'new':>8s} {'old':>8s}")
    sequence = [f"encoder {k}" for k in range(4)] + ["bottleneck"]
    for level in ("F3", "F2", "F1", "F0"):
        sequence += [f"decoder {level}" if level != "F0" else "decoder F0 (head0)", f"cell {level}"]
    sequence += ["head", "warp (resize + z-buffer)", "warp (gather)"]
    order = [k for k in sequence if k in p_old]
    for piece in order:
        print(f"  {piece:26s} {p_new.get(piece, 0.0):8.1f} {p_old[piece]:8.1f}")
    print(f"  {'forward (+ loss)':26s} {f_new:8.1f} {f_old:8.1f}")
    print(f"  {'backward + Adam':26s} {s_new - f_new:8.1f} {s_old - f_old:8.1f}")
    print(f"  {'step':26s} {s_new:8.1f} {s_old:8.1f}")


# ---------------------------------------------------------------------------------------------------- options
def channels_last(model: nn.Module) -> nn.Module:
    return model.to(memory_format=torch.channels_last)


def compiled(model: nn.Module) -> nn.Module:
    return torch.compile(model)  # type: ignore[return-value]


def option_setups(width: float) -> dict[str, Setup]:
    setups: dict[str, Setup] = {}
    for name in ("unet", "st-atte"):
        setups[f"{name} fp32"] = Setup(name, width)
        setups[f"{name} channels_last"] = Setup(name, width, wrap=channels_last)
        bf16 = Setup(name, width)
        bf16.context = lambda: torch.autocast("cpu", dtype=torch.bfloat16)
        setups[f"{name} bf16-mixed"] = bf16
        setups[f"{name} compile"] = Setup(name, width, wrap=compiled)
    return setups


def forward_flops(setups: dict[str, Setup], batch: dict[str, torch.Tensor]) -> dict[str, float]:
    """FLOPs of one forward (convolutions and matrix products, torch's FlopCounterMode) per setup."""
    from torch.utils.flop_counter import FlopCounterMode

    flops = {}
    for key, setup in setups.items():
        counter = FlopCounterMode(display=False)
        with torch.no_grad(), counter:
            setup.logits(batch)
        flops[key] = float(counter.get_total_flops())
    return flops


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--options", action="store_true", help="also time channels_last, torch.compile, bf16")
    parser.add_argument("--no-profile", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), batch {args.batch}, N = {N}; load {os.getloadavg()}")
    for size in args.sizes:
        width, w, h, steps = SIZES[size]
        batches = [make_batch(args.batch, w, h, seed) for seed in range(steps)]
        print(f"\n== {size}: width {width:g}, input {w}x{h} ==")
        setups = {"unet": Setup("unet", width)}
        for name in RECURRENT:
            setups[f"{name} new"] = Setup(name, width)
            setups[f"{name} old"] = Setup(name, width, old=True)
        times = interleaved(setups, batches, args.rounds)
        med = {key: statistics.median(v) for key, v in times.items()}
        best = {key: min(v) for key, v in times.items()}
        unet = med["unet"]
        print(
            f"{'model':9s} {'new ms (best)':>15s} {'x UNet':>7s} {'old ms (best)':>15s} {'x UNet':>7s} {'old/new':>8s}"
        )
        print(f"{'unet':9s} {1000 * unet:8.1f} ({1000 * best['unet']:5.1f}) {1.0:7.2f}")
        for name in RECURRENT:
            n_, o_ = med[f"{name} new"], med[f"{name} old"]
            print(
                f"{name:9s} {1000 * n_:8.1f} ({1000 * best[f'{name} new']:5.1f}) {n_ / unet:7.2f} "
                f"{1000 * o_:8.1f} ({1000 * best[f'{name} old']:5.1f}) {o_ / unet:7.2f} {o_ / n_:8.2f}"
            )
        flops = forward_flops(setups, batches[0])
        print(
            "forward GFLOP per batch (x UNet): "
            + ", ".join(f"{key} {flops[key] / 1e9:.2f} ({flops[key] / flops['unet']:.1f})" for key in setups)
        )
        st, t = med["st-atte new"], med["t-atte new"]
        print(f"ST-Atte / UNet {st / unet:.2f} (target <= 5.0 at the default size); T-Atte / ST-Atte {t / st:.2f}")
        if not args.no_profile:
            print_profile("st-atte", setups, batches, args.rounds)
        if args.options and size == "default":
            opts = option_setups(width)
            try:
                otimes = interleaved(opts, batches, args.rounds)
            except Exception as exc:  # torch.compile without a C compiler, bf16 without support
                print(f"options: {type(exc).__name__}: {str(exc).splitlines()[0]}")
                continue
            print(f"\n{'option':24s} {'ms (best)':>15s} {'x fp32':>7s} {'first step s':>12s}")
            for key, values in otimes.items():
                base = statistics.median(otimes[key.split()[0] + " fp32"])
                m = statistics.median(values)
                print(
                    f"{key:24s} {1000 * m:8.1f} ({1000 * min(values):5.1f}) {m / base:7.2f} "
                    f"{opts[key].first_step:12.1f}"
                )
        print(f"load after {size}: {os.getloadavg()}")


if __name__ == "__main__":
    main()
