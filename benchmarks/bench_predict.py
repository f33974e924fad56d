"""Streaming inference speed on the CPU (croptrail predict): frames/s of UNet and ST-Atte, the cost of Δ shown apart.

Each frame goes through what ``croptrail predict`` does per frame, timed part by part:

* **Δ** (ST models only, from the second frame on): paper Eq. 1 (:func:`models.registration.relative_camera_motion`,
  float64), :func:`~models.registration.compute_shift` on the previous frame's depth at the camera resolution
  (640x480, the simulator's and the D435i's), and the validity-aware resize to the network input
  (:class:`models.trained.ToNetworkSize`, paper Eq. 4), as training's dataset transform does;
* **input**: the RGB frame to a float tensor at the network size (``/ 255``, area resize, as ``SequenceDataset``);
* **network**: one eval-mode ``RecurrentSegmenter.step`` (state carried) or UNet forward, under inference_mode;
* **output**: the label map (argmax) and the confidence (max softmax, quantised to uint8).

Sizes: the CPU default (``params.yaml``: ``train.width`` 1/16; network 128x96, the issue's default size, and 96x64,
``train.size``) and the paper's (640x480 at width 1.0, 34.5 M / 42.3 M parameters: tens of seconds per frame on
a 2-core CPU, so it gets ``--paper-frames`` frames on both cores only unless ``--paper-one-thread``). Every size
runs with 2 threads (both cores) and 1 thread. The input is synthetic: a nadir camera 0.9 m over a bumpy ground
with 5 % depth holes, moving 0.4 m/s at 15 fps (the field preset), random RGB (speed does not depend on the
pixels). The machine's load average is printed beside the figures: other processes on the 2 cores slow
everything, the 2-thread runs most: OpenMP threads spin waiting for a busy core (see params.yaml train.threads);
``OMP_WAIT_POLICY=PASSIVE`` makes them sleep instead, which helps on a shared machine; ``croptrail predict`` sets
it unless the environment already does. The policy must be set before torch starts, so the benchmark runs itself
twice, side by side: PASSIVE (what predict uses) and ACTIVE (OpenMP's spinning), unless OMP_WAIT_POLICY is set.

    .venv/bin/python benchmarks/bench_predict.py [--frames 30] [--no-paper] [--paper-one-thread]
    OMP_WAIT_POLICY=ACTIVE .venv/bin/python benchmarks/bench_predict.py    # one policy only

Target: streaming ST-Atte at the default CPU size >= 15 frames/s on both cores, registration included.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from models.base import count_parameters
from models.recurrent import RecurrentSegmenter, build_model
from models.registration import compute_shift, relative_camera_motion
from models.trained import ToNetworkSize

CAMERA_W, CAMERA_H, FPS, SPEED = 640, 480, 15.0, 0.4
K = torch.tensor([[615.0, 0.0, 319.5], [0.0, 615.0, 239.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
#: nadir camera 0.9 m up: optical z down (-z base), image x = -y base, image y = -x base (forward is up)
T_BASE_CAMERA = torch.tensor(
    [[0.0, -1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.9], [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64
)
CLASSES, PRESET = 3, "field"
DEFAULT_WIDTH = 0.0625  # params.yaml train.width
TARGET_FPS = 15.0


@dataclass
class Row:
    model: str
    size: tuple[int, int]
    width: float
    threads: int
    frames: int
    delta_ms: float
    input_ms: float
    network_ms: float
    output_ms: float
    median_ms: float
    load: float

    @property
    def total_ms(self) -> float:
        return self.delta_ms + self.input_ms + self.network_ms + self.output_ms

    @property
    def fps(self) -> float:
        return 1000.0 / self.total_ms


def synthetic_recording(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, torch.Tensor]:
    """``(rgb [n, H, W, 3] uint8, depth [n, H, W] uint16 mm, T_odom_base [n, 4, 4] float64)``."""
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (n, CAMERA_H, CAMERA_W, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:CAMERA_H, 0:CAMERA_W]
    depth = np.empty((n, CAMERA_H, CAMERA_W), dtype=np.uint16)
    for k in range(n):
        bumps = 0.03 * np.sin(xx / 37.0 + k) * np.cos(yy / 23.0) + rng.normal(0, 0.003, (CAMERA_H, CAMERA_W))
        mm = np.round((0.9 - bumps) * 1000.0)
        mm[rng.random((CAMERA_H, CAMERA_W)) < 0.05] = 0  # holes
        depth[k] = mm.astype(np.uint16)
    poses = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    poses[:, 0, 3] = torch.arange(n, dtype=torch.float64) * (SPEED / FPS)
    return rgb, depth, poses


def run(
    name: str,
    size: tuple[int, int],
    width: float,
    threads: int,
    frames: int,
    warmup: int,
    data: tuple[np.ndarray, np.ndarray, torch.Tensor],
) -> Row:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    network = build_model(name, CLASSES, PRESET, width=width).eval()
    registered = isinstance(network, RecurrentSegmenter) and network.registered
    recurrent = isinstance(network, RecurrentSegmenter)
    w, h = size
    to_network = ToNetworkSize(size)
    rgb, depth, poses = data
    totals = np.zeros(4)
    per_frame: list[float] = []
    load = os.getloadavg()[0]
    with torch.inference_mode():
        if isinstance(network, RecurrentSegmenter):
            network.reset()
        for k in range(warmup + frames):
            i = k % len(rgb)
            t0 = time.perf_counter()
            registration = None
            if registered and k > 0:
                prev = (k - 1) % len(rgb)
                T = relative_camera_motion(T_BASE_CAMERA, poses[prev : prev + 1], poses[i : i + 1])
                d = torch.from_numpy(depth[prev].astype(np.float32) * np.float32(0.001))[None]
                shift, target_depth = compute_shift(d, T, K)
                item = to_network({"shift": shift, "target_depth": target_depth})
                registration = (item["shift"], item["target_depth"])
            t1 = time.perf_counter()
            image = torch.from_numpy(np.ascontiguousarray(rgb[i].transpose(2, 0, 1)))[None].float().div_(255.0)
            if (w, h) != (CAMERA_W, CAMERA_H):
                image = F.interpolate(image, size=(h, w), mode="area")
            t2 = time.perf_counter()
            if recurrent:
                assert isinstance(network, RecurrentSegmenter)
                logits = network.step(image, registration)
            else:
                logits = network(image)
            t3 = time.perf_counter()
            confidence, label = torch.softmax(logits, dim=1).max(dim=1)
            label_u8 = label.to(torch.uint8).numpy()
            conf_u8 = torch.round(confidence * 255.0).to(torch.uint8).numpy()
            t4 = time.perf_counter()
            assert label_u8.shape == conf_u8.shape == (1, h, w)
            if k >= warmup:
                totals += (t1 - t0, t2 - t1, t3 - t2, t4 - t3)
                per_frame.append((t4 - t0) * 1000.0)
    ms = totals / frames * 1000.0
    median = float(np.median(per_frame))
    return Row(name, size, width, threads, frames, *ms.tolist(), median, load=max(load, os.getloadavg()[0]))


def print_row(row: Row) -> None:
    size = f"{row.size[0]}x{row.size[1]}"
    print(
        f"  {row.model:8s} {size:>8s} {row.width:>7g} {row.threads:>3d} {row.frames:>4d} "
        f"{row.delta_ms:8.1f} {row.input_ms:7.1f} {row.network_ms:9.1f} {row.output_ms:7.1f} "
        f"{row.total_ms:9.1f} {row.median_ms:8.1f} {row.fps:8.2f} {row.load:6.2f}",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30, help="timed frames per run at the CPU sizes")
    parser.add_argument("--warmup", type=int, default=3, help="untimed frames first (the first carries no Δ)")
    parser.add_argument("--paper-frames", type=int, default=1, help="timed frames per run at the paper size")
    parser.add_argument("--no-paper", action="store_true", help="skip 640x480 at width 1.0")
    parser.add_argument("--paper-one-thread", action="store_true", help="also time the paper size on 1 thread")
    args = parser.parse_args()

    started = time.perf_counter()
    policy = os.environ.get("OMP_WAIT_POLICY", "unset (spinning)")
    print(f"torch {torch.__version__}, {os.cpu_count()} CPU(s), OMP_WAIT_POLICY {policy}")
    print(f"load average at start {os.getloadavg()}")
    print(
        f"camera {CAMERA_W}x{CAMERA_H} (Δ computed there, then resized to the network size); {CLASSES} classes, "
        f"{PRESET} preset; per-frame times in ms, the mean over the timed frames after {args.warmup} warm-up frames "
        "(median: of the whole frame; frames/s = 1000 / mean total)"
    )
    for name in ("unet", "st-atte"):
        for width in (DEFAULT_WIDTH, 1.0):
            with torch.device("meta"):
                n = count_parameters(build_model(name, CLASSES, PRESET, width=width))
            print(f"  {name} at width {width:g}: {n / 1e6:.2f} M parameters")
    data = synthetic_recording(8)
    header = (
        f"  {'model':8s} {'size':>8s} {'width':>7s} {'thr':>3s} {'n':>4s} {'Δ':>8s} {'input':>7s} {'network':>9s} "
        f"{'output':>7s} {'total':>9s} {'median':>8s} {'frames/s':>8s} {'load1':>6s}"
    )
    print(header)
    rows: list[Row] = []
    for size in ((128, 96), (96, 64)):
        for threads in (2, 1):
            for name in ("unet", "st-atte"):
                rows.append(run(name, size, DEFAULT_WIDTH, threads, args.frames, args.warmup, data))
                print_row(rows[-1])
    if not args.no_paper:
        for threads in (2, 1) if args.paper_one_thread else (2,):
            for name in ("unet", "st-atte"):
                # one warm-up frame: ST's first frame carries no Δ, so the timed one is a registered step
                rows.append(run(name, (CAMERA_W, CAMERA_H), 1.0, threads, args.paper_frames, 1, data))
                print_row(rows[-1])

    print("target: streaming ST-Atte at the default CPU size >= 15 frames/s on both cores, registration included")
    for row in rows:
        if row.model == "st-atte" and row.threads == 2 and row.width == DEFAULT_WIDTH:
            verdict = "met" if row.fps >= TARGET_FPS else "NOT met"
            print(
                f"  {row.size[0]}x{row.size[1]}, 2 threads: {row.fps:.1f} frames/s "
                f"(Δ {row.delta_ms:.1f} ms of {row.total_ms:.1f} ms per frame, load {row.load:.2f}): {verdict}"
            )
    for row in rows:
        if row.width == 1.0:
            print(
                f"paper size {row.model} {row.size[0]}x{row.size[1]} width 1.0, {row.threads} thread(s): "
                f"{row.total_ms / 1000:.1f} s per frame ({row.fps:.3f} frames/s; Δ {row.delta_ms:.0f} ms)"
            )
    print(f"load average at end {os.getloadavg()}; {time.perf_counter() - started:.0f} s in all")


def _each_policy() -> bool:
    """Run this benchmark once per OpenMP wait policy in child processes; False when the policy is already set."""
    if os.environ.get("OMP_WAIT_POLICY"):
        return False
    for policy in ("PASSIVE", "ACTIVE"):
        print(f"######## OMP_WAIT_POLICY={policy}", flush=True)
        subprocess.run(
            [sys.executable, __file__, *sys.argv[1:]], env={**os.environ, "OMP_WAIT_POLICY": policy}, check=True
        )
    return True


if __name__ == "__main__":
    if not _each_policy():
        main()
