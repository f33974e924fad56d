"""The refine stage: raw.zarr -> poses.zarr and reports/refine, in named steps.

    read recordings -> plan pairs, priors (wheel, Eq. 1; gyro rotation) and the priors' noise models ->
    estimate + pre-filter per pair (parallel, with the kiss-icp cross-checks) -> fuse in the factor graph
    (wheel, gyro and robust RGB-D factors) -> cross-check -> measure (RPE/ATE, GT-free alignment) -> write

A recording without wheel odometry (``wheel_pose`` not finite) is refined from the identity motion (with
the gyro's rotation when there is an IMU), with a warning: the pre-filter then has no prior to compare with
and accepts on the estimate's own fitness, and the graph links frames without an estimate by a factor that
carries no information.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from data_schema.camera import Camera
from data_schema.errors import StoreError
from data_schema.geometry import invert, nearest_rigid
from data_schema.poses import FusionInfo, KissIcpInfo, PairQuality, PosesAttrs, PosesWriter
from data_schema.provenance import EXTRACT_RUN_KEY, provenance_inputs, raw_fingerprint
from data_schema.raw import RawStore
from data_schema.spec import FLAG_NAMES, STATUS_NAMES
from data_schema.store import create_store, read
from stages.refine.config import RefineConfig
from stages.refine.errors import RefineError
from stages.refine.factor_graph import GraphInput, chained_start, optimise
from stages.refine.imu import GyroTrack, camera_rotation, integrate_gyro
from stages.refine.kiss import KissJob, KissResult, run_kiss_icp
from stages.refine.noise import (
    covariance_from_twist,
    gyro_rotation_sigma,
    to_base,
    to_camera,
    wheel_covariance,
    with_planar_motion,
)
from stages.refine.output import KissCrossCheck, RecordingOutput
from stages.refine.pairs import ChunkJob, ChunkResult, estimate_chunk
from stages.refine.quality import (
    FALLBACK_INPUT,
    FALLBACK_JUMP,
    FLAG_IMU,
    FLAG_KISS,
    FLAG_NO_WHEEL,
    FLAG_RETRY,
    PRUNED,
    REFINED,
    deviation,
    prior_bound,
)
from stages.refine.report import alignment, measure, write_report
from stages.runtime import InlineExecutor, StageContext, map_ordered

#: How many frame numbers a warning lists before it says "and N more".
LIST_AT_MOST = 8


@dataclass
class RecordingInput:
    name: str
    camera: Camera
    stamp_ns: NDArray[np.int64]
    wheel: NDArray[np.float64]
    gt: NDArray[np.float64] | None
    gyro: GyroTrack | None
    warnings: list[str] = field(default_factory=list)
    wheel_stamp_ns: NDArray[np.int64] | None = None  # native-rate odometry stamps
    wheel_twist_cov: NDArray[np.float64] | None = None  # [samples, 6, 6] as published, when meaningful
    #: the published layout's own RGB-D odometry (raw rgbd_odom_pose), passed through as a pose source
    rgbd_odom: NDArray[np.float64] | None = None

    @property
    def n(self) -> int:
        return len(self.stamp_ns)


@dataclass
class Plan:
    edges: NDArray[np.int32]
    priors: NDArray[np.float64]
    has_prior: NDArray[np.bool_]
    gyro_rotation: NDArray[np.float64] | None  # [edges, 3, 3] camera rotation from the gyro (NaN where uncovered)
    prior_kind: str
    prior_cov: NDArray[np.float64]  # [edges, 6, 6] camera-frame covariance of each prior (NaN: no prior)
    wheel_cov: NDArray[np.float64]  # [n-1, 6, 6] base-frame covariance of each consecutive wheel step
    gyro_base: NDArray[np.float64] | None  # [n-1, 3, 3] R_bi_bj of consecutive frames from the gyro (NaN: none)
    gyro_sigma: NDArray[np.float64] | None  # [n-1] rad
    noise_source: str  # "message covariance" | "params"


@dataclass
class RefineSummary:
    out: str
    report: str | None
    recordings: list[RecordingOutput]
    seconds: float
    consecutive_pairs: int
    timings: dict[str, float] = field(default_factory=dict)
    #: CPU seconds of the parallel work (pair jobs and kiss-icp subprocesses), wherever it ran.
    worker_cpu_seconds: float = 0.0

    @property
    def pairs_per_second(self) -> float:
        return self.consecutive_pairs / self.seconds if self.seconds > 0 else float("nan")


def run(config: RefineConfig, ctx: StageContext | None = None) -> RefineSummary:
    ctx = ctx or StageContext.inline()
    clock = _Clock()
    raw = _open_raw(config.raw)
    inputs = [_read_recording(raw, name, config) for name in raw.names]
    plans = [_plan(rec, config) for rec in inputs]
    clock.lap("read")
    chunk_results, kiss_results = _estimate(config, inputs, plans, ctx)
    clock.lap("estimate")
    outputs = [
        _assemble(rec, plan, chunk_results.get(rec.name, []), kiss_results.get(rec.name), config)
        for rec, plan in zip(inputs, plans, strict=True)
    ]
    for out in outputs:
        out.metrics = measure(out, config)
        out.metrics["alignment"] = alignment(out, raw.recording(out.name), config)
    clock.lap("fuse")
    _write_poses(config, raw, outputs)
    clock.lap("write")
    if config.report:
        write_report(config.report, config, outputs)
        clock.lap("report")
    pairs = sum(max(0, out.stamp_ns.size - 1) for out in outputs)
    cpu = sum(c.cpu_seconds for chunks in chunk_results.values() for c in chunks)
    cpu += sum(k.cpu_seconds for k in kiss_results.values())
    return RefineSummary(config.out, config.report, outputs, clock.total, pairs, clock.laps, cpu)


class _Clock:
    def __init__(self) -> None:
        self.start = self.last = time.perf_counter()
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = now - self.last
        self.last = now

    @property
    def total(self) -> float:
        return time.perf_counter() - self.start


# ---------------------------------------------------------------------------------------- read + plan


def _open_raw(path: str) -> RawStore:
    return RawStore.open(path)  # a StoreError names the file and what is wrong with it


def _read_recording(raw: RawStore, name: str, config: RefineConfig) -> RecordingInput:
    recording = raw.recording(name)
    where = recording.where
    camera = recording.camera  # a StoreError names an unreadable calibration attribute
    K, E = camera.K, camera.T_base_camera
    if K.shape != (3, 3) or E.shape != (4, 4) or not np.isfinite(K).all() or not np.isfinite(E).all():
        raise RefineError(
            f"{where}: K must be a finite 3x3 and T_base_camera a finite 4x4 matrix "
            f"(got {K.shape} and {E.shape}); fix the calibration and re-run `croptrail extract`."
        )
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RefineError(f"{where}: K has non-positive focal lengths {K[0, 0]}, {K[1, 1]}; the calibration is broken.")
    stamps = np.asarray(read(recording.stamp_ns), dtype=np.int64)
    warnings: list[str] = []
    wheel = _rigid(np.asarray(read(recording.wheel_pose), dtype=np.float64), "wheel_pose", warnings)
    gt = None
    if recording.gt_pose is not None:
        gt = _rigid(np.asarray(read(recording.gt_pose), dtype=np.float64), "gt_pose", warnings)
        if not np.isfinite(gt).all():
            bad = int((~np.isfinite(gt).all(axis=(1, 2))).sum())
            warnings.append(
                f"ground truth is missing for {bad} of {len(gt)} frames: metrics skip the pairs that touch them"
            )
    else:
        warnings.append("no ground truth: RPE and ATE are measured against the refined trajectory")
    have_wheel = np.isfinite(wheel).all(axis=(1, 2))
    if not have_wheel.any():
        warnings.append(
            "no wheel odometry (wheel_pose is not finite): every pair was refined from the identity motion "
            "and the gate could not compare estimates with a prior; check the recording's odometry"
        )
    elif not have_wheel.all():
        warnings.append(
            f"wheel odometry is missing for {int((~have_wheel).sum())} frames: their pairs start from the identity"
        )
    gyro = None
    if config.imu.enabled:
        imu = recording.streams.imu
        if imu is not None:
            T_base_imu = recording.attrs.T_base_imu
            if T_base_imu is None:
                warnings.append("the IMU has no extrinsics (T_base_imu); its axes are assumed to be base_link's")
            gyro = integrate_gyro(
                read(imu.stamp_ns),
                read(imu.angular_velocity),
                None if T_base_imu is None else np.asarray(T_base_imu, dtype=np.float64),
            )
            if gyro is None:
                warnings.append("the IMU stream has fewer than two usable samples: no gyro cross-check")
        else:
            warnings.append("no IMU stream: no gyro cross-check, the prior's rotation is the wheel's")
    if len(stamps) < 2:
        warnings.append(f"only {len(stamps)} frame(s): nothing to refine, the refined trajectory is the wheel's")
    elif len(stamps) <= config.delta_max:
        warnings.append(
            f"only {len(stamps)} frames, not more than delta_max={config.delta_max}: no gap pairs, and "
            f"nothing is measured over {config.delta_max} frames"
        )
    wheel_stamps, twist_cov = None, None
    wheel_stream = recording.streams.wheel
    if config.wheel_noise.use_message_covariance and wheel_stream.twist_covariance is not None:
        wheel_stamps = np.asarray(read(wheel_stream.stamp_ns), dtype=np.int64)
        twist_cov = np.asarray(read(wheel_stream.twist_covariance), dtype=np.float64)
        usable = [covariance_from_twist(c, 1.0, 1.0) is not None for c in twist_cov[:: max(1, len(twist_cov) // 50)]]
        if not any(usable):
            why = "NaN" if not np.isfinite(twist_cov).all() else "all zeros or unknown (-1)"
            warnings.append(
                f"the odometry messages' twist covariance is {why}: the wheel noise model comes from "
                "params (refine.wheel_noise)"
            )
            wheel_stamps, twist_cov = None, None
    rgbd_odom = None
    if recording.rgbd_odom_pose is not None:
        rgbd_odom = np.asarray(read(recording.rgbd_odom_pose), dtype=np.float64)
    return RecordingInput(name, camera, stamps, wheel, gt, gyro, warnings, wheel_stamps, twist_cov, rgbd_odom)


def _finite_poses(poses: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Per pose of ``[n, 4, 4]``: whether every entry is finite (NaN marks a frame without a pose)."""
    return np.asarray(np.isfinite(poses).all(axis=(1, 2)))


#: Rotations further than this from orthonormal are reported when they are projected back onto SO(3).
ORTHONORMAL_TOLERANCE = 1e-6


def _rigid(poses: NDArray[np.float64], name: str, warnings: list[str]) -> NDArray[np.float64]:
    """Poses projected onto SE(3): chaining and inverting slightly non-orthonormal rotations (printed pose
    files) as if they were rigid compounds the error into the fused trajectory."""
    projected, error = nearest_rigid(poses)
    if error <= ORTHONORMAL_TOLERANCE:
        return poses  # rigid to rounding: kept bit for bit
    warnings.append(
        f"{name} rotations are up to {error:.1e} off orthonormal; they were projected onto the "
        "nearest rotations (check how the poses were written)"
    )
    return projected


def _plan(rec: RecordingInput, config: RefineConfig) -> Plan:
    """Every edge (consecutive, and the gap edges) with its prior camera motion and the prior's noise model."""
    n = rec.n
    edges = [(i, i + 1) for i in range(n - 1)]
    for gap in config.gap_list:
        edges += [(i, i + gap) for i in range(0, n - gap, config.graph.gap_stride)]
    e = np.array(sorted(edges), dtype=np.int32).reshape(-1, 2)
    E = rec.camera.T_base_camera
    have = _finite_poses(rec.wheel)
    has_prior = have[e[:, 0]] & have[e[:, 1]] if len(e) else np.zeros(0, bool)
    base = np.tile(np.eye(4), (len(e), 1, 1))
    if has_prior.any():
        w = rec.wheel
        base[has_prior] = invert(w[e[has_prior, 0]]) @ w[e[has_prior, 1]]  # T_base_i_base_j
    seconds = (rec.stamp_ns[e[:, 1]] - rec.stamp_ns[e[:, 0]]) * 1e-9 if len(e) else np.zeros(0)
    wheel_cov, noise_source = _wheel_covariances(rec, config)
    cov_base = np.full((len(e), 6, 6), np.nan)
    for k in np.flatnonzero(has_prior):
        i, j = int(e[k, 0]), int(e[k, 1])
        if noise_source == "params":
            cov_base[k] = wheel_covariance(base[k], float(seconds[k]), config.wheel_noise)
        else:  # white velocity noise: the steps' covariances add up
            cov_base[k] = wheel_cov[i:j].sum(axis=0)
    gyro_rotation = gyro_base = gyro_sigma = None
    kind = "wheel" if have.all() else "wheel (identity where missing)" if have.any() else "identity"
    if rec.gyro is not None and len(e):
        covered = rec.gyro.covers(rec.stamp_ns[e[:, 0]]) & rec.gyro.covers(rec.stamp_ns[e[:, 1]])
        R = np.full((len(e), 3, 3), np.nan)
        R_base_all = np.full((len(e), 3, 3), np.nan)
        if covered.any():
            R_base = rec.gyro.relative(rec.stamp_ns[e[covered, 0]], rec.stamp_ns[e[covered, 1]])
            R_base_all[covered] = R_base
            R[covered] = camera_rotation(R_base, E)
            if config.imu.prior:
                base[covered, :3, :3] = R_base
                kind += " translation + gyro rotation"
                for k in np.flatnonzero(covered & has_prior):
                    sigma = gyro_rotation_sigma(float(seconds[k]), config.imu)
                    cov_base[k, :3, :] = 0.0
                    cov_base[k, :, :3] = 0.0
                    cov_base[k, :3, :3] = np.eye(3) * sigma**2
        gyro_rotation = R
        if config.imu.factor:
            consecutive = (e[:, 1] - e[:, 0]) == 1
            gyro_base = np.full((max(n - 1, 0), 3, 3), np.nan)
            gyro_base[e[consecutive, 0]] = R_base_all[consecutive]
            gyro_sigma = np.array(
                [
                    gyro_rotation_sigma(float((rec.stamp_ns[k + 1] - rec.stamp_ns[k]) * 1e-9), config.imu)
                    for k in range(n - 1)
                ]
            )
    priors = invert(E) @ invert(base) @ E if len(e) else np.zeros((0, 4, 4))
    prior_cov = np.full((len(e), 6, 6), np.nan)
    for k in np.flatnonzero(has_prior):
        prior_cov[k] = to_camera(cov_base[k], E)
    return Plan(e, priors, has_prior, gyro_rotation, kind, prior_cov, wheel_cov, gyro_base, gyro_sigma, noise_source)


def _wheel_covariances(rec: RecordingInput, config: RefineConfig) -> tuple[NDArray[np.float64], str]:
    """Base-frame covariance of every consecutive wheel step: from the messages where meaningful, else params."""
    n = rec.n
    cov = np.zeros((max(n - 1, 0), 6, 6))
    have = _finite_poses(rec.wheel)
    use_messages = rec.wheel_twist_cov is not None and rec.wheel_stamp_ns is not None and len(rec.wheel_stamp_ns) > 1
    period = float(np.median(np.diff(rec.wheel_stamp_ns)) * 1e-9) if use_messages else 0.0  # type: ignore[arg-type,type-var]  # use_messages: not None; median of int64 is float64
    source = "message covariance" if use_messages else "params"
    for k in range(n - 1):
        step = invert(rec.wheel[k]) @ rec.wheel[k + 1] if have[k] and have[k + 1] else np.eye(4)
        dt = float((rec.stamp_ns[k + 1] - rec.stamp_ns[k]) * 1e-9)
        floor = np.diag(
            [np.radians(config.wheel_noise.rotation_floor_deg) ** 2] * 3 + [config.wheel_noise.translation_floor**2] * 3
        )
        cov[k] = wheel_covariance(step, dt, config.wheel_noise)
        if use_messages:
            mid = (rec.stamp_ns[k] + rec.stamp_ns[k + 1]) // 2
            sample = int(np.clip(np.searchsorted(rec.wheel_stamp_ns, mid), 0, len(rec.wheel_stamp_ns) - 1))  # type: ignore[arg-type]
            measured = covariance_from_twist(rec.wheel_twist_cov[sample], dt, period)  # type: ignore[index]
            if measured is not None:  # the floor keeps an exactly-zero axis of a message from locking the graph
                # planar odometry leaves height, roll and pitch unknown: the robot stays on the ground
                cov[k] = with_planar_motion(measured + floor, step, config.wheel_noise)
    return cov, source


# ------------------------------------------------------------------------------------------- estimate


def _estimate(
    config: RefineConfig, inputs: list[RecordingInput], plans: list[Plan], ctx: StageContext
) -> tuple[dict[str, list[ChunkResult]], dict[str, KissResult]]:
    threads = _threads_per_job(ctx)
    jobs: list[Any] = []
    if config.kiss_icp.enabled:
        jobs += [
            KissJob(config.raw, rec.name, config, rec.camera.K.tolist(), _camera_deltas(rec))
            for rec in inputs
            if rec.n >= 2
        ]
    for rec, plan in zip(inputs, plans, strict=True):
        step = config.chunk_frames
        for lo in range(0, max(rec.n - 1, 0), step):
            hi = min(rec.n - 1, lo + step)
            mask = (plan.edges[:, 0] >= lo) & (plan.edges[:, 0] < hi)
            if not mask.any():
                continue
            edges = plan.edges[mask]
            jobs.append(
                ChunkJob(
                    config.raw,
                    rec.name,
                    config,
                    rec.camera,
                    lo,
                    int(edges[:, 1].max()),
                    (lo, hi),
                    edges,
                    plan.priors[mask],
                    plan.has_prior[mask],
                    plan.prior_cov[mask],
                    threads,
                )
            )
    n_pairs = sum(len(p.edges) for p in plans)
    results = map_ordered(
        ctx.executor,
        _dispatch,
        jobs,
        progress=ctx.progress,
        description=f"refine {n_pairs} frame pairs of {len(inputs)} recording(s)",
    )
    chunks: dict[str, list[ChunkResult]] = {}
    kiss: dict[str, KissResult] = {}
    for result in results:
        if isinstance(result, KissResult):
            kiss[result.recording] = result
        else:
            chunks.setdefault(result.recording, []).append(result)
    return chunks, kiss


def _camera_deltas(rec: RecordingInput) -> list[list[list[float]]]:
    """``T_ck_c(k+1)`` (camera k+1 in camera k) of the wheel prior per consecutive pair: kiss-icp's prediction."""
    E = rec.camera.T_base_camera
    w = rec.wheel
    deltas = invert(E) @ invert(w[:-1]) @ w[1:] @ E
    finite = _finite_poses(deltas)
    listed: list[list[list[float]]] = np.where(finite[:, None, None], deltas, np.nan).tolist()
    return listed


def _dispatch(job: ChunkJob | KissJob) -> ChunkResult | KissResult:
    if isinstance(job, KissJob):
        return run_kiss_icp(job)
    return estimate_chunk(job)


def _threads_per_job(ctx: StageContext) -> int:
    """Open3D threads per worker: all cores inline, cores / workers in a local pool, 1 elsewhere."""
    if isinstance(ctx.executor, InlineExecutor):
        return 0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // ctx.workers) if ctx.workers > 0 else 1


# ------------------------------------------------------------------------------------------- assemble


_PAIR_COLUMNS = ("fitness", "rmse", "photometric", "cost", "prior_cost", "deviation_t", "deviation_r", "mahalanobis")


@dataclass
class MergedPairs:
    """The chunks' per-pair estimates of one recording, in the plan's edge order."""

    status: NDArray[np.uint8]
    estimate: NDArray[np.float64]
    columns: dict[str, NDArray[np.float32]]
    covariance: NDArray[np.float64]
    retried: NDArray[np.bool_]
    problems: dict[int, str]
    failures: dict[tuple[int, int], str]
    probes: dict[int, NDArray[np.float32]]
    depth_medians: list[float]
    seconds: float


def _assemble(
    rec: RecordingInput, plan: Plan, chunks: list[ChunkResult], kiss: KissResult | None, config: RefineConfig
) -> RecordingOutput:
    """One recording's output from its chunks: merge, fuse, flag, report."""
    merged = _merge_chunks(plan, chunks)  # the chunks' estimates, in edge order
    accepted = merged.status == REFINED
    fusion = _fuse(rec, plan, merged.estimate, merged.covariance, accepted, config)  # wheel + gyro + RGB-D factors
    status = merged.status.copy()
    status[accepted & np.isfinite(fusion.weights) & (fusion.weights < config.graph.downweighted)] = PRUNED
    refined = rec.wheel.copy() if rec.n == 1 and np.isfinite(rec.wheel[0]).all() else fusion.poses
    trajectories = _trajectories(rec, refined, kiss)
    final = _pair_motions(refined, plan.edges, rec.camera.T_base_camera)  # what the fused poses say of each pair
    flags = _source_flags(plan, merged.retried) | _imu_flags(plan, final, config)
    kiss_flags, kiss_tracking = _kiss_flags(trajectories, final, plan.edges, rec.camera.T_base_camera, config)
    flags |= kiss_flags
    warnings = rec.warnings + _warnings(
        plan, status, flags, merged.problems, merged.failures, merged.columns, kiss, config
    )
    if not fusion.converged:
        warnings.append(fusion.message)
    if "kiss_icp" in trajectories and not kiss_tracking["tracking"]:
        warnings.append(f"kiss-icp is not tracking: {kiss_tracking['reason']}; no pair is flagged from it")
    motion = np.where(accepted[:, None, None], merged.estimate, plan.priors)
    return RecordingOutput(
        name=rec.name,
        camera=rec.camera,
        stamp_ns=rec.stamp_ns,
        trajectories=trajectories,
        pairs=_pair_quality(plan, merged, status=status, flags=flags, motion=motion, weights=fusion.weights),
        fusion=FusionInfo(config.graph.fusion, fusion.converged, fusion.message, plan.noise_source),
        kiss=KissCrossCheck(kiss, kiss_tracking),
        prior_kind=plan.prior_kind,
        estimate=merged.estimate,
        probes=merged.probes,
        depth_median=float(np.median(merged.depth_medians)) if merged.depth_medians else float("nan"),
        seconds=merged.seconds,
        warnings=warnings,
    )


def _merge_chunks(plan: Plan, chunks: list[ChunkResult]) -> MergedPairs:
    """Scatter each chunk's rows into the plan's edge order (chunks hold any subset of the edges)."""
    n_edges = len(plan.edges)
    index = {(int(i), int(j)): k for k, (i, j) in enumerate(plan.edges)}
    merged = MergedPairs(
        status=np.zeros(n_edges, np.uint8),
        estimate=np.full((n_edges, 4, 4), np.nan),
        columns={name: np.full(n_edges, np.nan, np.float32) for name in _PAIR_COLUMNS},
        covariance=np.full((n_edges, 6, 6), np.nan),
        retried=np.zeros(n_edges, bool),
        problems={},
        failures={},
        probes={},
        depth_medians=[],
        seconds=0.0,
    )
    for chunk in chunks:
        rows = np.array([index[(int(i), int(j))] for i, j in chunk.edges], dtype=np.intp)
        merged.status[rows] = chunk.status
        merged.estimate[rows] = chunk.estimate
        for name in _PAIR_COLUMNS:
            merged.columns[name][rows] = getattr(chunk, name)
        merged.retried[rows] = chunk.retried
        merged.covariance[rows] = chunk.covariance
        merged.problems.update(chunk.problems)
        merged.failures.update(
            {(int(chunk.edges[e, 0]), int(chunk.edges[e, 1])): msg for e, msg in chunk.failures.items()}
        )
        merged.probes.update(chunk.probes)
        merged.depth_medians += [m for m in chunk.depth_median.values() if np.isfinite(m)]
        merged.seconds += chunk.seconds
    return merged


def _trajectories(
    rec: RecordingInput, refined: NDArray[np.float64], kiss: KissResult | None
) -> dict[str, NDArray[np.float64]]:
    """Every trajectory of the recording in the base frame: wheel, refined, and kiss-icp, RGB-D odometry and ground
    truth where there are (kiss-icp's camera poses are moved to the base frame at the wheel's first pose)."""
    E = rec.camera.T_base_camera
    trajectories = {"wheel": rec.wheel, "refined": refined}
    if kiss is not None and kiss.status == "ok" and kiss.poses is not None and len(kiss.poses) == rec.n:
        origin = rec.wheel[0] if rec.n and np.isfinite(rec.wheel[0]).all() else np.eye(4)
        trajectories["kiss_icp"] = origin @ E @ kiss.poses @ invert(E)
    if rec.rgbd_odom is not None:
        trajectories["rgbd_odom"] = rec.rgbd_odom
    if rec.gt is not None:
        trajectories["gt"] = rec.gt
    return trajectories


def _pair_motions(poses: NDArray[np.float64], edges: NDArray[np.int32], E: NDArray[np.float64]) -> NDArray[np.float64]:
    """``T_ci_cj`` (camera j in camera i) of each edge (i, j) by a base-frame trajectory."""
    if not len(edges):
        return np.zeros((0, 4, 4))
    motions: NDArray[np.float64] = invert(E) @ invert(poses[edges[:, 1]]) @ poses[edges[:, 0]] @ E
    return motions


def _source_flags(plan: Plan, retried: NDArray[np.bool_]) -> NDArray[np.uint8]:
    flags = np.zeros(len(plan.edges), np.uint8)
    flags[~plan.has_prior] |= FLAG_NO_WHEEL
    flags[retried] |= FLAG_RETRY
    return flags


def _imu_flags(plan: Plan, final: NDArray[np.float64], config: RefineConfig) -> NDArray[np.uint8]:
    """FLAG_IMU where the fused rotation of a pair disagrees with the integrated gyro by more than allowed."""
    flags = np.zeros(len(plan.edges), np.uint8)
    if plan.gyro_rotation is None:
        return flags
    for k in range(len(plan.edges)):
        if np.isfinite(plan.gyro_rotation[k]).all():
            T = np.eye(4)
            T[:3, :3] = plan.gyro_rotation[k]
            if deviation(final[k], T)[1] > config.imu.max_disagreement_deg:
                flags[k] |= FLAG_IMU
    return flags


def _kiss_flags(
    trajectories: dict[str, NDArray[np.float64]],
    final: NDArray[np.float64],
    edges: NDArray[np.int32],
    E: NDArray[np.float64],
    config: RefineConfig,
) -> tuple[NDArray[np.uint8], dict[str, Any]]:
    """FLAG_KISS where kiss-icp, when it tracks at all, disagrees with the fused motion of a pair; and the verdict on
    whether it tracks."""
    flags = np.zeros(len(edges), np.uint8)
    if "kiss_icp" not in trajectories:
        return flags, {"tracking": False, "reason": "kiss-icp did not run or produced no trajectory"}
    kiss_motion = _pair_motions(trajectories["kiss_icp"], edges, E)
    tracking = _kiss_tracking(kiss_motion, final, edges, config)
    if tracking["tracking"]:
        for k in range(len(edges)):
            dt, dr = deviation(kiss_motion[k], final[k])
            if dt > config.kiss_icp.disagreement or dr > config.kiss_icp.disagreement_deg:
                flags[k] |= FLAG_KISS
    return flags, tracking


def _pair_quality(
    plan: Plan,
    merged: MergedPairs,
    *,
    status: NDArray[np.uint8],
    flags: NDArray[np.uint8],
    motion: NDArray[np.float64],
    weights: NDArray[np.float64],
) -> PairQuality:
    """The poses store's per-pair record: what was estimated, how it was judged, and its uncertainty."""
    variances = np.einsum("nii->ni", merged.covariance)
    columns = merged.columns
    return PairQuality(
        source=plan.edges[:, 0].astype(np.int32),
        target=plan.edges[:, 1].astype(np.int32),
        fitness=columns["fitness"],
        rmse=columns["rmse"],
        status=status,
        flags=flags,
        motion=motion,
        prior=plan.priors,
        photometric=columns["photometric"],
        cost=columns["cost"],
        prior_cost=columns["prior_cost"],
        prior_deviation=columns["deviation_t"],
        prior_deviation_deg=columns["deviation_r"],
        prior_mahalanobis=columns["mahalanobis"],
        sigma_translation=np.sqrt(variances[:, 3:].sum(axis=1)).astype(np.float32),
        sigma_rotation_deg=np.degrees(np.sqrt(variances[:, :3].sum(axis=1))).astype(np.float32),
        weight=weights.astype(np.float32),
    )


def _kiss_tracking(
    kiss_motion: NDArray[np.float64], final: NDArray[np.float64], edges: NDArray[np.int32], config: RefineConfig
) -> dict[str, Any]:
    """Whether kiss-icp tracks: its consecutive motions must agree with the refined ones to within
    ``tracking_ratio`` of the motion per pair (a cross-check that cannot follow the motion checks nothing)."""
    consecutive = (edges[:, 1] - edges[:, 0]) == 1
    if not consecutive.any():
        return {"tracking": False, "reason": "no consecutive pairs"}
    diff = np.array([deviation(kiss_motion[k], final[k])[0] for k in np.flatnonzero(consecutive)])
    motion = np.linalg.norm(final[consecutive, :3, 3], axis=1)
    median_diff, median_motion = float(np.nanmedian(diff)), float(np.nanmedian(motion))
    tracking = bool(
        np.isfinite(median_diff) and median_diff <= config.kiss_icp.tracking_ratio * max(median_motion, 1e-4)
    )
    reason = (
        f"its median per-pair motion differs from the refined one by {1000 * median_diff:.1f} mm, "
        f"{100 * median_diff / max(median_motion, 1e-9):.0f} % of the median motion per pair "
        f"({1000 * median_motion:.1f} mm)"
    )
    if not tracking:
        reason += (
            "; point-to-point ICP on these clouds is geometrically degenerate or under-constrained (e.g. a "
            "flat soil plane, or too few points at this stride)"
        )
    return {
        "tracking": tracking,
        "reason": reason,
        "median_disagreement_m": median_diff,
        "median_motion_m": median_motion,
    }


@dataclass
class Fusion:
    poses: NDArray[np.float64]
    weights: NDArray[np.float64]
    mahalanobis: NDArray[np.float64]
    converged: bool
    message: str


def _fuse(
    rec: RecordingInput,
    plan: Plan,
    estimate: NDArray[np.float64],
    covariance: NDArray[np.float64],
    accepted: NDArray[np.bool_],
    config: RefineConfig,
) -> Fusion:
    """The factor graph (or the chain) over the accepted estimates, in the base frame."""
    E = rec.camera.T_base_camera
    n_edges = len(plan.edges)
    measured = np.full((n_edges, 4, 4), np.nan)
    measured_cov = np.full((n_edges, 6, 6), np.nan)
    use = accepted & np.isfinite(covariance).all(axis=(1, 2)) & np.isfinite(estimate).all(axis=(1, 2))
    for k in np.flatnonzero(use):
        measured[k] = E @ invert(estimate[k]) @ invert(E)  # T_bi_bj
        measured_cov[k] = to_base(covariance[k], E)
    data = GraphInput(
        rec.n, rec.wheel, plan.wheel_cov, plan.gyro_base, plan.gyro_sigma, plan.edges, measured, measured_cov, use
    )
    if rec.n < 2:
        poses = np.tile(np.eye(4), (rec.n, 1, 1))
        return Fusion(poses, np.full(n_edges, np.nan), np.full(n_edges, np.nan), True, "nothing to fuse")
    if config.graph.fusion == "chain":
        return Fusion(
            chained_start(data),
            np.full(n_edges, np.nan),
            np.full(n_edges, np.nan),
            True,
            "chain of the accepted consecutive estimates",
        )
    result = optimise(data, config.graph)
    return Fusion(result.poses, result.weights, result.mahalanobis, result.converged, result.message)


def _warnings(
    plan: Plan,
    status: NDArray[np.uint8],
    flags: NDArray[np.uint8],
    problems: dict[int, str],
    failures: dict[tuple[int, int], str],
    cols: dict[str, NDArray[np.float32]],
    kiss: KissResult | None,
    config: RefineConfig,
) -> list[str]:
    notes = []
    if problems:
        frames = sorted(problems)
        pairs = int((status == FALLBACK_INPUT).sum())
        notes.append(
            f"{len(frames)} frame(s) could not be registered, their {pairs} pair(s) kept the prior: "
            + "; ".join(problems[f] for f in frames[:LIST_AT_MOST])
            + _more(frames)
        )
    jumps = np.flatnonzero(status == FALLBACK_JUMP)
    if len(jumps):
        shown = [
            f"{plan.edges[k, 0]}->{plan.edges[k, 1]} ({1000 * cols['deviation_t'][k]:.0f} mm, "
            f"{cols['deviation_r'][k]:.1f} deg from the prior of "
            f"{1000 * np.linalg.norm(plan.priors[k][:3, 3]):.0f} mm: {cols['mahalanobis'][k]:.1f} sigma)"
            for k in jumps[:LIST_AT_MOST]
        ]
        notes.append(
            f"{len(jumps)} estimate(s) lie further from the prior than its noise model allows (beyond "
            f"{prior_bound(config.gate.prior_tail):.1f} sigma, tail {config.gate.prior_tail:g}) and were left out "
            "of the graph: "
            + ", ".join(shown)
            + _more(jumps)
            + ". Check for dropped frames, a stuck or spinning wheel or wrong stamps there, or loosen "
            "refine.wheel_noise if the odometry is rougher than its model."
        )
    if failures:
        keys = sorted(failures)
        notes.append(
            f"Open3D failed on {len(keys)} pair(s), which kept the prior: "
            + ", ".join(f"{i}->{j} ({failures[(i, j)]})" for i, j in keys[:LIST_AT_MOST])
            + _more(keys)
        )
    imu = np.flatnonzero(flags & FLAG_IMU)
    if len(imu):
        notes.append(
            f"{len(imu)} pair(s) rotate more than {config.imu.max_disagreement_deg} deg away from the gyro: "
            + ", ".join(f"{plan.edges[k, 0]}->{plan.edges[k, 1]}" for k in imu[:LIST_AT_MOST])
            + _more(imu)
        )
    if kiss is not None and kiss.status != "ok":
        notes.append(kiss.message)
    return notes


def _more(items: Any) -> str:
    return f" (and {len(items) - LIST_AT_MOST} more)" if len(items) > LIST_AT_MOST else ""


# ---------------------------------------------------------------------------------------------- write


def _write_poses(config: RefineConfig, raw: RawStore, outputs: list[RecordingOutput]) -> None:
    provenance = {
        "config": config.model_dump(mode="json"),
        "inputs": provenance_inputs(raw=raw.store),
        EXTRACT_RUN_KEY: raw_fingerprint(raw.store),
        "recordings": [o.name for o in outputs],
    }
    try:
        with create_store(config.out, "poses", provenance=provenance) as writer:
            poses = PosesWriter(writer)
            for out in outputs:
                kiss = out.kiss.result
                attrs = PosesAttrs(
                    T_base_camera=out.camera.T_base_camera.tolist(),
                    K=out.camera.K.tolist(),
                    method=config.method,
                    polish=config.polish,
                    prior=out.prior_kind,
                    delta_max=config.delta_max,
                    status_names=list(STATUS_NAMES),
                    flag_names={str(k): v for k, v in FLAG_NAMES.items()},
                    kiss_icp=None
                    if kiss is None
                    else KissIcpInfo(kiss.status, kiss.message, kiss.frames_done, out.kiss.tracking),
                    reference=out.reference,
                    warnings=out.warnings,
                    fusion=out.fusion,
                )
                poses.recording(out.name, attrs, out.stamp_ns, out.trajectories, out.pairs)
    except StoreError:
        raise
    except OSError as exc:
        raise RefineError(f"cannot write {config.out}: {exc}. Check the path and free space.") from None
