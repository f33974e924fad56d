"""The parallel unit of refine: a block of consecutive source frames and every edge leaving them.

For each edge the core reads like the method: initial guess from the prior (wheel, Eq. 1) -> estimate
(Open3D) -> quality of estimate and prior -> gate -> record. A job reads its frames from the raw store
itself (read-only), so only small arrays travel between processes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from stages.refine.config import RefineConfig
from stages.refine.frames import Camera, Frame, build_frame
from stages.refine.quality import FALLBACK_FAILED, FALLBACK_INPUT, REFINED, decide, deviation, quality


@dataclass(frozen=True)
class ChunkJob:
    raw: str
    recording: str
    config: RefineConfig
    camera: Camera
    first: int                      # first frame this job reads
    last: int                       # last frame this job reads (inclusive)
    sources: tuple[int, int]        # [lo, hi): the source frames whose probes this job returns
    edges: NDArray[np.int32]        # [n, 2] (source, target)
    priors: NDArray[np.float64]     # [n, 4, 4] prior T_cj_ci of each edge
    has_prior: NDArray[np.bool_]    # [n] whether the prior comes from wheel odometry
    threads: int = 0                # Open3D threads in this process (0 = leave as is)


@dataclass
class ChunkResult:
    recording: str
    edges: NDArray[np.int32]
    status: NDArray[np.uint8]
    estimate: NDArray[np.float64]   # [n, 4, 4]; NaN where no estimate exists
    fitness: NDArray[np.float32]
    rmse: NDArray[np.float32]
    photometric: NDArray[np.float32]
    cost: NDArray[np.float32]
    prior_cost: NDArray[np.float32]
    prior_fitness: NDArray[np.float32]
    deviation_t: NDArray[np.float32]
    deviation_r: NDArray[np.float32]
    retried: NDArray[np.bool_]                  # accepted only on the geometric second try
    seconds: float
    problems: dict[int, str]                    # frame -> why it could not be used
    failures: dict[int, str]                    # edge index (in this job) -> Open3D's message
    probes: dict[int, NDArray[np.float32]]      # source frame -> probe points (camera frame)
    depth_median: dict[int, float]
    cpu_seconds: float = 0.0                    # CPU time of this job (all its threads)


def estimate_chunk(job: ChunkJob) -> ChunkResult:
    started, cpu = time.perf_counter(), time.process_time()
    if job.threads > 0:
        import open3d as o3d

        o3d.utility.set_max_threads(job.threads)
    from stages.refine.open3d_backend import EstimationFailed, Estimator

    frames = _load_frames(job)
    estimator = Estimator(job.config, job.camera)
    n = len(job.edges)
    out = ChunkResult(
        recording=job.recording, edges=job.edges, status=np.zeros(n, np.uint8), estimate=np.full((n, 4, 4), np.nan),
        fitness=np.zeros(n, np.float32), rmse=np.full(n, np.nan, np.float32), photometric=np.full(n, np.nan, np.float32),
        cost=np.full(n, np.inf, np.float32), prior_cost=np.full(n, np.inf, np.float32), prior_fitness=np.zeros(n, np.float32),
        deviation_t=np.full(n, np.nan, np.float32), deviation_r=np.full(n, np.nan, np.float32),
        retried=np.zeros(n, bool), seconds=0.0,
        problems={f.index: f.problem for f in frames.values() if f.problem},
        failures={}, probes={}, depth_median={},
    )
    for k in range(*job.sources):
        if k in frames:
            out.probes[k] = frames[k].probe_points
            valid = frames[k].depth[frames[k].depth > 0]
            out.depth_median[k] = float(np.median(valid)) if valid.size else float("nan")
    gate = job.config.gate
    K = job.camera.K
    accepted: dict[int, NDArray[np.float64]] = {}  # source frame -> accepted consecutive estimate
    order = np.lexsort((job.edges[:, 0], job.edges[:, 1] - job.edges[:, 0]))  # consecutive edges first
    for e in order:
        i, j = int(job.edges[e, 0]), int(job.edges[e, 1])
        src, dst, prior = frames[i], frames[j], job.priors[e]
        q_prior = quality(src, dst, prior, K, gate)
        out.prior_cost[e], out.prior_fitness[e] = q_prior.cost, q_prior.fitness
        if src.problem or dst.problem:
            out.status[e] = FALLBACK_INPUT
            continue
        try:
            chained = _chain(accepted, i, j)
            if chained is not None:  # a gap edge whose consecutive steps were all accepted: polish that chain
                try:
                    T = estimator.refine(src, dst, chained)
                except EstimationFailed:
                    T = estimator.estimate(src, dst, prior)
            else:
                T = estimator.estimate(src, dst, prior)
        except EstimationFailed as exc:
            out.status[e] = FALLBACK_FAILED
            out.failures[e] = str(exc)
            continue
        prior_t, use_prior = float(np.linalg.norm(prior[:3, 3])), bool(job.has_prior[e])
        q = quality(src, dst, T, K, gate)
        dev_t, dev_r = deviation(T, prior)
        status = decide(q, q_prior, dev_t, dev_r, prior_t, gate, use_prior)
        if status != REFINED and gate.geometric_retry and job.config.method != "icp_point_to_plane":
            try:  # second try: geometry only, from the prior
                T2 = estimator.geometric(src, dst, prior)
                q2 = quality(src, dst, T2, K, gate)
                dev2_t, dev2_r = deviation(T2, prior)
                status2 = decide(q2, q_prior, dev2_t, dev2_r, prior_t, gate, use_prior)
                if status2 == REFINED:
                    T, q, dev_t, dev_r, status = T2, q2, dev2_t, dev2_r, status2
                    out.retried[e] = True
            except EstimationFailed:
                pass
        out.estimate[e] = T
        out.fitness[e], out.rmse[e], out.photometric[e], out.cost[e] = q.fitness, q.rmse, q.photometric, q.cost
        out.deviation_t[e], out.deviation_r[e] = dev_t, dev_r
        out.status[e] = status
        if j == i + 1 and out.status[e] == REFINED:
            accepted[i] = T
    out.seconds = time.perf_counter() - started
    out.cpu_seconds = time.process_time() - cpu
    return out


def _chain(accepted: dict[int, NDArray[np.float64]], i: int, j: int) -> NDArray[np.float64] | None:
    """``T_cj_ci`` composed of accepted consecutive estimates i -> i+1 -> ... -> j, or None if one is missing."""
    if j - i < 2 or any(k not in accepted for k in range(i, j)):
        return None
    T = np.eye(4)
    for k in range(i, j):
        T = accepted[k] @ T
    return T


def _load_frames(job: ChunkJob) -> dict[int, Frame]:
    import zarr

    group = zarr.open_group(job.raw, mode="r")[job.recording]
    rgb = group["rgb"][job.first : job.last + 1]
    depth = group["depth"][job.first : job.last + 1]
    return {job.first + k: build_frame(job.first + k, rgb[k], depth[k], job.camera, job.config) for k in range(len(rgb))}
