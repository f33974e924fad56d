"""One parallel job of ``croptrail register``: the shift matrices of one shard of samples.

A job receives only paths and numbers (it is pickled to a worker process or a dask worker), reads
the depth frames its samples need, computes Δ with :mod:`models.registration` in batches of frame
pairs, and writes its whole shard of the image arrays into the store being built. The small
per-sample arrays are returned and written by the parent, since they live in one chunk.
"""

from __future__ import annotations

import multiprocessing
import time
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from data_schema.camera import Camera
from data_schema.registration import RegistrationWriter
from data_schema.spec import SHIFT_INVALID
from data_schema.store import ZArray, array_at, open_group_read, read
from models.registration import STATIC_TOLERANCE, compute_shift, relative_camera_motion
from stages.register.errors import RegisterError


@dataclass(frozen=True)
class ShardJob:
    store_path: str
    raw: str
    poses: str
    source: str
    spacing: str
    lo: int
    hi: int
    #: recording index per sample of this shard, its frames, and the names the indices point to
    recording: NDArray[np.int32]
    frames: NDArray[np.int32]
    recordings: tuple[str, ...]
    cameras: dict[str, Camera]
    width: int
    height: int
    scale: float
    device: str
    batch_pairs: int
    torch_threads: int | None


@dataclass
class ShardResult:
    source: str
    spacing: str
    lo: int
    hi: int
    valid_fraction: NDArray[np.float32]
    pairs: int
    static_pairs: int
    seconds: float


def register_shard(job: ShardJob) -> ShardResult:
    started = time.perf_counter()
    _set_threads(job.torch_threads)
    device = torch.device(job.device)
    n, length = job.frames.shape
    shift = np.full((n, length - 1, job.height, job.width, 2), SHIFT_INVALID, np.int16)
    depth = np.zeros((n, length - 1, job.height, job.width), np.uint16)
    valid = np.zeros((n, length - 1), np.float32)
    raw = open_group_read(job.raw)
    poses = open_group_read(job.poses)
    static = 0
    for r in np.unique(job.recording):
        name = job.recordings[int(r)]
        rows = np.flatnonzero(job.recording == r)
        pairs = [(int(s), p, int(job.frames[s, p]), int(job.frames[s, p + 1])) for s in rows for p in range(length - 1)]
        depth_m = _load_depth(array_at(raw, f"{name}/depth"), sorted({i for _, _, i, _ in pairs}), job, name, rows)
        trajectory = torch.from_numpy(np.asarray(read(array_at(poses, f"{name}/{job.source}")), dtype=np.float64))
        camera = job.cameras[name]
        K = torch.tensor(camera.K, dtype=torch.float64, device=device)
        E = torch.tensor(camera.T_base_camera, dtype=torch.float64)
        for start in range(0, len(pairs), job.batch_pairs):
            batch = pairs[start : start + job.batch_pairs]
            i = torch.tensor([b[2] for b in batch])
            j = torch.tensor([b[3] for b in batch])
            T = relative_camera_motion(E, trajectory[i], trajectory[j])  # float64 on the CPU, then moved
            static += int(((T - torch.eye(4, dtype=T.dtype)).abs().amax(dim=(1, 2)) <= STATIC_TOLERANCE).sum())
            d = torch.from_numpy(np.stack([depth_m[f] for f in i.tolist()])).to(device)
            s, z = compute_shift(d, T.to(device), K)
            q, mm, fraction = _encode(s, z, job.scale)
            for k, (row, p, _, _) in enumerate(batch):
                torch.from_numpy(shift[row, p]).copy_(q[k])  # strided -> interleaved in one pass
                torch.from_numpy(depth[row, p]).copy_(mm[k])
                valid[row, p] = float(fraction[k])
    RegistrationWriter.attach(job.store_path).write_shard(job.source, job.spacing, job.lo, shift, depth)
    pairs_done = n * (length - 1)
    return ShardResult(
        job.source, job.spacing, job.lo, job.hi, valid, pairs_done, static, time.perf_counter() - started
    )


def _encode(shift: torch.Tensor, z: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The store's fixed point, computed where Δ is (same rounding as data_schema.registration.encode_shift:
    half to even), returned on the CPU: int16 shift, uint16 millimetres, share of valid pixels.
    Arithmetic only: masked writes are slow on the CPU."""
    q = torch.nan_to_num(torch.round(shift * (1.0 / scale)), nan=float(SHIFT_INVALID)).to(torch.int16)
    # z_j is 0 where unknown; a known depth never rounds to 0 mm (it would read as unknown)
    mm = torch.maximum(torch.round(z * 1000.0), (z > 0).to(z.dtype)).clamp_(max=65535).to(torch.int32).to(torch.uint16)
    du = shift[..., 0]
    fraction = (du == du).to(torch.float32).mean(dim=(1, 2))
    return q.cpu(), mm.cpu(), fraction.cpu()


def _load_depth(
    array: ZArray, frames: list[int], job: ShardJob, name: str, rows: NDArray[np.int64]
) -> dict[int, NDArray[np.float32]]:
    """Depth in metres of the given frames; one slice read when they are dense, frame by frame otherwise."""
    lo, hi = frames[0], frames[-1] + 1
    if hi - lo <= 2 * len(frames):
        block = read(array, slice(lo, hi))
        images = {f: block[f - lo] for f in frames}
    else:
        images = {f: read(array, f) for f in frames}
    out = {}
    for f, mm in images.items():
        if not mm.any():
            sample = job.lo + int(next(s for s in rows if f in job.frames[s, :-1]))
            raise RegisterError(
                f"{job.raw}: frame {f} of recording {name} has no depth reading at all (every pixel is 0), so no shift "
                f"matrix can be computed from it (sample {sample} of spacing {job.spacing!r} starts a pair there). "
                "Check the depth topic of that bag; drop the frame's samples from sequences.zarr or re-extract."
            )
        out[f] = mm.astype(np.float32) * np.float32(0.001)
    return out


def _set_threads(threads: int | None) -> None:
    """One torch thread per worker process unless told otherwise: the pool already fills every core."""
    if threads is not None:
        torch.set_num_threads(threads)
    elif multiprocessing.parent_process() is not None:
        torch.set_num_threads(1)
