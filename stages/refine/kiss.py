"""The kiss-icp cross-check of one recording, guarded: a subprocess that may abort without taking refine down."""

from __future__ import annotations

import json
import os
import re
import resource
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from stages.refine.config import RefineConfig

#: The worker's command line without its two arguments (JOB.json OUT.npz).
WORKER_COMMAND: tuple[str, ...] = (sys.executable, "-m", "stages.refine.kiss_worker")


@dataclass(frozen=True)
class KissJob:
    raw: str
    recording: str
    config: RefineConfig
    K: list[list[float]]
    prior_deltas: list[list[list[float]]] | None = None  # T_c(k)_c(k+1) of the wheel prior: kiss-icp's prediction
    command: tuple[str, ...] = field(default_factory=lambda: WORKER_COMMAND)  # read when the job is made


@dataclass
class KissResult:
    recording: str
    status: str  # "ok" | "aborted" | "failed" | "timeout"
    message: str
    poses: NDArray[np.float64] | None = None  # T_c0_ck, [n, 4, 4]
    frames_done: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0  # CPU time of the kiss-icp subprocess


def run_kiss_icp(job: KissJob) -> KissResult:
    before = _children_cpu()
    result = _run_kiss_icp(job)
    result.cpu_seconds = _children_cpu() - before
    return result


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _run_kiss_icp(job: KissJob) -> KissResult:
    import time

    cfg = job.config.kiss_icp
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="croptrail-kiss-") as tmp:
        job_path, out_path = Path(tmp) / "job.json", Path(tmp) / "poses.npz"
        job_path.write_text(
            json.dumps(
                {
                    "raw": job.raw,
                    "recording": job.recording,
                    "K": job.K,
                    "stride": cfg.stride,
                    "depth_min": job.config.depth_min,
                    "depth_trunc": job.config.depth_trunc,
                    "max_range": cfg.max_range,
                    "min_range": cfg.min_range,
                    "deskew": cfg.deskew,
                    "voxel_size": cfg.voxel_size,
                    "initial_threshold": cfg.initial_threshold,
                    "min_motion_th": cfg.min_motion_th,
                    "threads": 1,
                    "prior_deltas": job.prior_deltas if cfg.wheel_prediction else None,
                }
            )
        )
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            proc = subprocess.run(
                [*job.command, str(job_path), str(out_path)],
                capture_output=True,
                text=True,
                timeout=cfg.timeout_s,
                env=env,
            )
        except subprocess.TimeoutExpired as exc:
            done = _frames_done(exc.stderr.decode() if isinstance(exc.stderr, bytes) else (exc.stderr or ""))
            return KissResult(
                job.recording,
                "timeout",
                f"kiss-icp did not finish within {cfg.timeout_s:.0f} s "
                f"(after {done} frames); raise refine.kiss_icp.timeout_s or disable it",
                None,
                done,
                time.perf_counter() - started,
            )
        done = _frames_done(proc.stderr)
        seconds = time.perf_counter() - started
        if proc.returncode != 0:
            if proc.returncode < 0 or proc.returncode == 134:
                sig = -proc.returncode if proc.returncode < 0 else signal.SIGABRT
                name = signal.Signals(sig).name if sig in signal.Signals._value2member_map_ else str(sig)
                message = (
                    f"kiss-icp aborted ({name}) after {done} frames: its C++ core rejected the input "
                    f"({_last_error(proc.stderr)}). The refined trajectory is unaffected; kiss_icp is left out."
                )
                return KissResult(job.recording, "aborted", message, None, done, seconds)
            return KissResult(
                job.recording,
                "failed",
                f"kiss-icp failed (exit {proc.returncode}) after {done} frames: {_last_error(proc.stderr)}",
                None,
                done,
                seconds,
            )
        try:
            poses = np.load(out_path)["poses"]
        except (OSError, KeyError, ValueError) as exc:
            return KissResult(job.recording, "failed", f"kiss-icp wrote no readable result: {exc}", None, done, seconds)
    if not np.isfinite(poses).all():
        return KissResult(job.recording, "failed", "kiss-icp produced non-finite poses", None, done, seconds)
    return KissResult(job.recording, "ok", f"kiss-icp tracked {len(poses)} frames", poses, len(poses), seconds)


def _frames_done(stderr: str) -> int:
    found = re.findall(r"^frame (\d+)$", stderr or "", flags=re.MULTILINE)
    return int(found[-1]) + 1 if found else 0


def _last_error(stderr: str) -> str:
    lines = [
        line.strip()
        for line in (stderr or "").splitlines()
        if line.strip() and not re.match(r"^frame \d+$", line.strip())
    ]
    return lines[-1][:300] if lines else "no message"
