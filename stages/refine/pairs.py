"""The parallel unit of refine: a block of consecutive source frames and every edge leaving them.

For each edge the core reads like the method: initial guesses (the prior from wheel + gyro, Eq. 1, and
constant velocity, identity, the chained estimates) -> coarse estimate from each, the best by the image
cost -> full-resolution stages -> covariance from the information matrices -> pre-filter against the
prior's noise model -> record. Fusion (the factor graph) happens once per recording, in ``run``. A job reads
its frames from the raw store itself (read-only), so only small arrays travel between processes.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from data_schema.camera import Camera
from data_schema.geometry import invert
from data_schema.store import array_at, open_group_read, read
from stages.refine.config import PHOTOMETRIC_METHODS, RefineConfig
from stages.refine.frames import Frame, build_frame
from stages.refine.information import estimate_covariance, photometric_information
from stages.refine.noise import log_se3, mahalanobis
from stages.refine.quality import (
    FALLBACK_FAILED,
    FALLBACK_INPUT,
    FALLBACK_QUALITY,
    REFINED,
    Quality,
    decide,
    deviation,
    quality,
)

if TYPE_CHECKING:
    from stages.refine.open3d_backend import Estimator


@dataclass(frozen=True)
class ChunkJob:
    raw: str
    recording: str
    config: RefineConfig
    camera: Camera
    first: int  # first frame this job reads
    last: int  # last frame this job reads (inclusive)
    sources: tuple[int, int]  # [lo, hi): the source frames whose probes this job returns
    edges: NDArray[np.int32]  # [n, 2] (source, target)
    priors: NDArray[np.float64]  # [n, 4, 4] prior T_cj_ci of each edge
    has_prior: NDArray[np.bool_]  # [n] whether the prior comes from wheel odometry
    prior_cov: NDArray[np.float64]  # [n, 6, 6] the prior's covariance (camera frame, left perturbation of T_cj_ci)
    threads: int = 0  # Open3D threads in this process (0 = leave as is)


@dataclass
class ChunkResult:
    recording: str
    edges: NDArray[np.int32]
    status: NDArray[np.uint8]
    estimate: NDArray[np.float64]  # [n, 4, 4]; NaN where no estimate exists
    fitness: NDArray[np.float32]
    rmse: NDArray[np.float32]
    photometric: NDArray[np.float32]
    cost: NDArray[np.float32]
    prior_cost: NDArray[np.float32]
    prior_fitness: NDArray[np.float32]
    deviation_t: NDArray[np.float32]
    deviation_r: NDArray[np.float32]
    retried: NDArray[np.bool_]  # accepted only on the geometric second try
    seconds: float
    problems: dict[int, str]  # frame -> why it could not be used
    failures: dict[int, str]  # edge index (in this job) -> Open3D's message
    probes: dict[int, NDArray[np.float32]]  # source frame -> probe points (camera frame)
    depth_median: dict[int, float]
    covariance: NDArray[np.float64] = field(
        default_factory=lambda: np.zeros((0, 6, 6))
    )  # [n, 6, 6] camera frame; NaN = none
    mahalanobis: NDArray[np.float32] = field(default_factory=lambda: np.zeros(0, np.float32))  # [n] from the prior
    cpu_seconds: float = 0.0  # CPU time of this job (all its threads)


def estimate_chunk(job: ChunkJob) -> ChunkResult:
    started, cpu = time.perf_counter(), time.process_time()
    if job.threads > 0:
        import open3d as o3d

        o3d.utility.set_max_threads(job.threads)
    from stages.refine.open3d_backend import Estimator

    frames = _load_frames(job)
    estimator = Estimator(job.config, job.camera)
    n = len(job.edges)
    out = ChunkResult(
        recording=job.recording,
        edges=job.edges,
        status=np.zeros(n, np.uint8),
        estimate=np.full((n, 4, 4), np.nan),
        fitness=np.zeros(n, np.float32),
        rmse=np.full(n, np.nan, np.float32),
        photometric=np.full(n, np.nan, np.float32),
        cost=np.full(n, np.inf, np.float32),
        prior_cost=np.full(n, np.inf, np.float32),
        prior_fitness=np.zeros(n, np.float32),
        deviation_t=np.full(n, np.nan, np.float32),
        deviation_r=np.full(n, np.nan, np.float32),
        retried=np.zeros(n, bool),
        seconds=0.0,
        problems={f.index: f.problem for f in frames.values() if f.problem},
        failures={},
        probes={},
        depth_median={},
        covariance=np.full((n, 6, 6), np.nan),
        mahalanobis=np.full(n, np.nan, np.float32),
    )
    for k in range(*job.sources):
        if k in frames:
            out.probes[k] = frames[k].probe_points
            valid = frames[k].depth[frames[k].depth > 0]
            out.depth_median[k] = float(np.median(valid)) if valid.size else float("nan")
    accepted: dict[int, NDArray[np.float64]] = {}  # source frame -> accepted consecutive estimate
    order = np.lexsort((job.edges[:, 0], job.edges[:, 1] - job.edges[:, 0]))  # consecutive edges first
    for e in order:
        _estimate_edge(job, int(e), frames, estimator, accepted, out)
    out.seconds = time.perf_counter() - started
    out.cpu_seconds = time.process_time() - cpu
    return out


def _estimate_edge(
    job: ChunkJob,
    e: int,
    frames: dict[int, Frame],
    estimator: Estimator,
    accepted: dict[int, NDArray[np.float64]],
    out: ChunkResult,
) -> None:
    """initial guesses (prior, constant velocity, identity, chain) -> coarse stage from each, keep the best by the
    image cost -> fine stages -> pre-filter against the prior's noise model and the prior's image cost -> record."""
    from stages.refine.open3d_backend import EstimationFailed

    config, gate, K = job.config, job.config.gate, job.camera.K
    i, j = int(job.edges[e, 0]), int(job.edges[e, 1])
    src, dst, prior = frames[i], frames[j], job.priors[e]
    q_prior = quality(src, dst, prior, K, gate)
    out.prior_cost[e], out.prior_fitness[e] = q_prior.cost, q_prior.fitness
    if src.problem or dst.problem:
        out.status[e] = FALLBACK_INPUT
        return
    best: tuple[float, NDArray[np.float64], Quality] | None = None
    failures: list[str] = []
    for T0 in _starts(config.starts, prior, accepted, i, j):
        try:
            T = estimator.coarse(src, dst, T0)
        except EstimationFailed as exc:
            failures.append(str(exc))
            continue
        q = quality(src, dst, T, K, gate)
        if best is None or q.cost < best[0]:
            best = (q.cost, T, q)
    if best is not None:
        # the full-resolution levels continue where the coarse stage converged (explains the images better than
        # the prior); elsewhere only the ICP polish gets a try
        converged = not np.isfinite(q_prior.cost) or best[0] < q_prior.cost
        for T in estimator.fine(src, dst, best[1], full_resolution=converged):
            q = quality(src, dst, T, K, gate)
            if q.cost <= best[0]:
                best = (q.cost, T, q)
    use_prior = bool(job.has_prior[e])
    prior_cov = job.prior_cov[e] if use_prior and np.isfinite(job.prior_cov[e]).all() else None
    status = FALLBACK_FAILED
    if best is not None:
        T, q = best[1], best[2]
        cov = _covariance(estimator, src, dst, T, q, K, config)
        status, distance = _gate(T, q, cov, prior, prior_cov, q_prior, config)
        if status != REFINED and gate.geometric_retry and config.method != "icp_point_to_plane":
            try:  # second try: geometry only, from the prior
                T2 = estimator.geometric(src, dst, prior)
                q2 = quality(src, dst, T2, K, gate)
                cov2 = _covariance(estimator, src, dst, T2, q2, K, config)
                status2, distance2 = _gate(T2, q2, cov2, prior, prior_cov, q_prior, config)
                if status2 == REFINED:
                    T, q, cov, status, distance = T2, q2, cov2, status2, distance2
                    out.retried[e] = True
            except EstimationFailed:
                pass
        dev_t, dev_r = deviation(T, prior)
        out.estimate[e] = T
        out.covariance[e] = cov if cov is not None else np.nan
        out.mahalanobis[e] = distance
        out.fitness[e], out.rmse[e], out.photometric[e], out.cost[e] = q.fitness, q.rmse, q.photometric, q.cost
        out.deviation_t[e], out.deviation_r[e] = dev_t, dev_r
    else:
        out.failures[e] = "; ".join(dict.fromkeys(failures)) or "no start converged"
    out.status[e] = status
    if j == i + 1 and status == REFINED:
        accepted[i] = out.estimate[e]


def _starts(
    names: Sequence[str], prior: NDArray[np.float64], accepted: dict[int, NDArray[np.float64]], i: int, j: int
) -> list[NDArray[np.float64]]:
    """The distinct initial guesses of one pair (two closer than 1 mm and 0.05 deg count once)."""
    starts: list[NDArray[np.float64]] = []
    for name in names:
        T = None
        if name == "prior":
            T = prior
        elif name == "identity":
            T = np.eye(4)
        elif name == "constant_velocity" and j == i + 1 and (i - 1) in accepted:
            T = accepted[i - 1]
        elif name == "chain":
            T = _chain(accepted, i, j)
        if T is None:
            continue
        if all(_distinct(T, S) for S in starts):
            starts.append(T)
    return starts


def _distinct(T: NDArray[np.float64], S: NDArray[np.float64]) -> bool:
    """Two starts closer than 1 mm and 0.05 deg lead to the same basin."""
    dt, dr = deviation(T, S)
    return dt > 1e-3 or dr > 0.05


def _covariance(
    estimator: Estimator,
    src: Frame,
    dst: Frame,
    T: NDArray[np.float64],
    q: Quality,
    K: NDArray[np.float64],
    config: RefineConfig,
) -> NDArray[np.float64] | None:
    """Covariance of the estimate (camera frame, left perturbation of ``T_cj_ci``), or None when the images
    do not constrain it (no correspondences)."""
    info_geometric = estimator.information(src, dst, T)
    photometric = config.method in PHOTOMETRIC_METHODS
    info_photometric, n_photometric = photometric_information(src, dst, T, K, config.gate) if photometric else (None, 0)
    return estimate_covariance(info_geometric, info_photometric, n_photometric, q, config)


def _gate(
    T: NDArray[np.float64],
    q: Quality,
    cov: NDArray[np.float64] | None,
    prior: NDArray[np.float64],
    prior_cov: NDArray[np.float64] | None,
    q_prior: Quality,
    config: RefineConfig,
) -> tuple[int, float]:
    """(status, Mahalanobis distance of the estimate from the prior under both noise models)."""
    if cov is None:
        return FALLBACK_QUALITY, float("nan")
    distance = float("nan")
    if prior_cov is not None:
        distance = mahalanobis(log_se3(T @ invert(prior)), prior_cov + cov)
    return decide(q, q_prior, distance, config.gate, prior_cov is not None), distance


def _chain(accepted: dict[int, NDArray[np.float64]], i: int, j: int) -> NDArray[np.float64] | None:
    """``T_cj_ci`` composed of accepted consecutive estimates i -> i+1 -> ... -> j, or None if one is missing."""
    if j - i < 2 or any(k not in accepted for k in range(i, j)):
        return None
    T = np.eye(4)
    for k in range(i, j):
        T = accepted[k] @ T
    return T


def _load_frames(job: ChunkJob) -> dict[int, Frame]:
    root = open_group_read(job.raw)
    frames = slice(job.first, job.last + 1)
    rgb = read(array_at(root, f"{job.recording}/rgb"), frames)
    depth = read(array_at(root, f"{job.recording}/depth"), frames)
    return {
        job.first + k: build_frame(job.first + k, rgb[k], depth[k], job.camera, job.config) for k in range(len(rgb))
    }
