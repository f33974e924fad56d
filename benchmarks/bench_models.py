"""Model sizes and inference speed: parameters at width 1.0 and streaming forward time per 640x480 frame.

Parameter counts are compared with the paper-scale figures (UNet ~34.5 M, ST-Atte SB20 ~42.3 M). The time
per frame is one eval-mode ``step`` (recurrent models: state carried, ST: registered with a real Δ of a
5 cm sideways move at 0.8 m), the best of ``--repeats`` after one warm-up, with the torch threads given.

    .venv/bin/python benchmarks/bench_models.py [--widths 0.25 0.125] [--models unet st-atte] [--full]

``--full`` adds width 1.0 (paper size; tens of seconds per frame on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import time

import torch

from models.base import count_parameters
from models.recurrent import MODEL_NAMES, RecurrentSegmenter, build_model
from models.registration import compute_shift

H, W, CLASSES = 480, 640, 3
PAPER = {"unet": 34.5e6, "st-atte": 42.3e6}


def frame_time(name: str, width: float, preset: str, repeats: int) -> float:
    torch.manual_seed(0)
    model = build_model(name, CLASSES, preset, width=width).eval()  # type: ignore[arg-type]
    frame = torch.rand(1, 3, H, W)
    K = torch.tensor([[615.0, 0.0, 319.5], [0.0, 615.0, 239.5], [0.0, 0.0, 1.0]])
    motion = torch.eye(4)
    motion[0, 3] = 0.05
    registration = compute_shift(torch.full((1, H, W), 0.8), motion, K)
    best = float("inf")
    with torch.inference_mode():
        for k in range(repeats + 1):
            start = time.perf_counter()
            if isinstance(model, RecurrentSegmenter):
                if k == 0:
                    model.reset()
                    model.step(frame)  # a state to carry
                    start = time.perf_counter()
                model.step(frame, registration)
            else:
                model(frame)
            if k > 0:
                best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=list(MODEL_NAMES), choices=list(MODEL_NAMES))
    parser.add_argument("--widths", nargs="+", type=float, default=[0.25, 0.125])
    parser.add_argument("--preset", default="field", choices=["field", "glasshouse"])
    parser.add_argument("--full", action="store_true", help="also time width 1.0 (slow on CPU)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    widths = ([1.0] if args.full else []) + [w for w in args.widths if w != 1.0]

    print(f"parameters at width 1.0 ({args.preset} preset, {CLASSES} classes)")
    for name in args.models:
        with torch.device("meta"):
            n = count_parameters(build_model(name, CLASSES, args.preset))  # type: ignore[arg-type]
        paper = f"  (paper ~{PAPER[name] / 1e6:.1f} M)" if name in PAPER else ""
        print(f"  {name:10s} {n / 1e6:7.2f} M{paper}")
    print(f"forward time per {W}x{H} frame, eval, batch 1, {args.threads} thread(s), best of {args.repeats}")
    header = "".join(f"{f'w={w:g}':>12s}" for w in widths)
    print(f"  {'model':10s}{header}")
    for name in args.models:
        cells = "".join(f"{frame_time(name, w, args.preset, args.repeats) * 1e3:10.0f}ms" for w in widths)
        print(f"  {name:10s}{cells}", flush=True)


if __name__ == "__main__":
    main()
