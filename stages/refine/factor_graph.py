"""Fusion of wheel odometry, the gyro and the RGB-D estimates in a GTSAM factor graph.

One node per frame: the base pose ``X_k = T_odom_base_k``. Factors (all ``BetweenFactorPose3`` on
``inv(X_i) X_j`` except the anchor):

- an anchor on the first node at the first wheel pose (the trajectory stays in the odom frame);
- wheel odometry between consecutive frames, with its own noise model (the messages' covariance where
  meaningful, else params) in all six axes: height, roll and pitch, which planar odometry messages mark
  unknown, get the params model's planar-motion sigmas (``noise.with_planar_motion``), so a frame whose
  RGB-D estimates all fell back follows the wheels instead of floating;
- the gyro's rotation between consecutive frames (translation left free by a huge sigma), under the same
  robust kernel (a biased or saturated gyro must not override consistent images);
- every RGB-D estimate that passed the pre-filter, consecutive and gap pairs, with its information matrix
  moved into the base frame, under a robust kernel (Cauchy by default) so that one wrong estimate is
  down-weighted instead of bending the trajectory;
- where a consecutive pair has neither wheel nor an estimate, a very weak identity factor keeps the graph
  connected.

Levenberg-Marquardt starts from the chained estimates (the prior where no estimate passed). When it does
not converge (iteration limit, a non-finite or increased error), the chained estimates are kept and the
result says so: the report and the warnings carry it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import numpy as np
from numpy.typing import NDArray

from data_schema.geometry import invert
from stages.refine.config import GraphConfig
from stages.refine.noise import mahalanobis

if TYPE_CHECKING:
    import gtsam

#: Sigma of a factor that only keeps the graph connected (m, rad): no information.
DISCONNECTED_SIGMA = 10.0
#: Sigma of the translation of a rotation-only (gyro) factor, m.
FREE_TRANSLATION_SIGMA = 1e3
#: Anchor of the first pose.
ANCHOR_SIGMA = 1e-6


@dataclass
class GraphInput:
    n_frames: int
    wheel: NDArray[np.float64]  # [n, 4, 4] T_odom_base (NaN where missing)
    wheel_cov: NDArray[np.float64]  # [n-1, 6, 6] base-frame covariance of each consecutive wheel step
    gyro_rotation: NDArray[np.float64] | None  # [n-1, 3, 3] R_bi_bj (NaN where uncovered)
    gyro_sigma: NDArray[np.float64] | None  # [n-1] rad
    edges: NDArray[np.int32]  # [e, 2]
    measured: NDArray[np.float64]  # [e, 4, 4] T_bi_bj of the RGB-D estimates (NaN where none)
    measured_cov: NDArray[np.float64]  # [e, 6, 6] base-frame covariance
    use: NDArray[np.bool_]  # [e] estimates that enter the graph


@dataclass
class GraphResult:
    poses: NDArray[np.float64]  # [n, 4, 4] T_odom_base
    initial: NDArray[np.float64]  # the chained start
    converged: bool
    message: str
    weights: NDArray[np.float64]  # [e] robust weight of each RGB-D factor (NaN: not in the graph)
    mahalanobis: NDArray[np.float64]  # [e] whitened residual of each RGB-D factor after optimisation
    iterations: int
    initial_error: float
    final_error: float


def chained_start(data: GraphInput) -> NDArray[np.float64]:
    """Base poses from the accepted consecutive estimates, the wheel step where none, identity where neither."""
    n = data.n_frames
    poses = np.empty((n, 4, 4))
    poses[0] = data.wheel[0] if np.isfinite(data.wheel[0]).all() else np.eye(4)
    step = _consecutive_steps(data)
    for k in range(n - 1):
        poses[k + 1] = poses[k] @ step[k]
    return poses


def _consecutive_steps(data: GraphInput) -> NDArray[np.float64]:
    n = data.n_frames
    steps = np.tile(np.eye(4), (max(n - 1, 0), 1, 1))
    w = data.wheel
    have = _finite_poses(w)
    for k in range(n - 1):
        if have[k] and have[k + 1]:
            steps[k] = invert(w[k]) @ w[k + 1]
            if data.gyro_rotation is not None and np.isfinite(data.gyro_rotation[k]).all():
                steps[k][:3, :3] = data.gyro_rotation[k]
    gaps = data.edges[:, 1] - data.edges[:, 0]
    for e in np.flatnonzero((gaps == 1) & data.use):
        steps[data.edges[e, 0]] = data.measured[e]
    return steps


def optimise(data: GraphInput, config: GraphConfig) -> GraphResult:
    import gtsam

    n = data.n_frames
    start = chained_start(data)
    e_count = len(data.edges)
    weights = np.full(e_count, np.nan)
    whitened = np.full(e_count, np.nan)
    if n < 2:
        return GraphResult(start, start, True, "fewer than two frames: nothing to fuse", weights, whitened, 0, 0.0, 0.0)
    graph, values = _build_graph(data, config, start)  # wheel, gyro and RGB-D factors over the chained start
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iterations)
    initial_error = float(graph.error(values))
    try:
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        result = optimizer.optimize()
        iterations = int(optimizer.iterations())
        final_error = float(graph.error(result))
        poses = np.stack([result.atPose3(k).matrix() for k in range(n)])
    except RuntimeError as exc:  # an indeterminant system: GTSAM raises from C++
        return GraphResult(
            start,
            start,
            False,
            f"the factor graph could not be solved ({str(exc).splitlines()[0]}); the chained estimates were kept",
            weights,
            whitened,
            0,
            initial_error,
            float("nan"),
        )
    problem = _solver_problem(poses, initial_error, final_error, iterations, config)
    if problem is not None:
        return GraphResult(
            start,
            start,
            False,
            f"the factor graph {problem}; the chained estimates were kept",
            weights,
            whitened,
            iterations,
            initial_error,
            final_error,
        )
    for e in np.flatnonzero(data.use):
        i, j = int(data.edges[e, 0]), int(data.edges[e, 1])
        residual = invert(data.measured[e]) @ invert(poses[i]) @ poses[j]
        whitened[e] = mahalanobis(np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(residual))), data.measured_cov[e])
        weights[e] = _weight(whitened[e], config)
    return GraphResult(
        poses,
        start,
        True,
        f"converged in {iterations} iterations (error {initial_error:.4g} -> {final_error:.4g})",
        weights,
        whitened,
        iterations,
        initial_error,
        final_error,
    )


def _build_graph(
    data: GraphInput, config: GraphConfig, start: NDArray[np.float64]
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The factor graph: an anchor on frame 0, wheel odometry between consecutive frames (a weak tie where a gap
    has neither wheel nor estimate), the gyro's rotation, and the robust RGB-D estimates over their pairs."""
    import gtsam

    n = data.n_frames
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(n):
        values.insert(k, gtsam.Pose3(start[k]))
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(start[0]), gtsam.noiseModel.Isotropic.Sigma(6, ANCHOR_SIGMA)))
    robust = _robust(config)
    w = data.wheel
    have = _finite_poses(w)
    consecutive_estimate = np.zeros(max(n - 1, 0), bool)
    gaps = data.edges[:, 1] - data.edges[:, 0]
    consecutive_estimate[data.edges[(gaps == 1) & data.use, 0]] = True
    for k in range(n - 1):
        if have[k] and have[k + 1]:
            graph.add(
                gtsam.BetweenFactorPose3(k, k + 1, gtsam.Pose3(invert(w[k]) @ w[k + 1]), _gaussian(data.wheel_cov[k]))
            )
        elif not consecutive_estimate[k]:
            graph.add(
                gtsam.BetweenFactorPose3(
                    k, k + 1, gtsam.Pose3(np.eye(4)), gtsam.noiseModel.Isotropic.Sigma(6, DISCONNECTED_SIGMA)
                )
            )
        if data.gyro_rotation is not None and data.gyro_sigma is not None and np.isfinite(data.gyro_rotation[k]).all():
            T = np.eye(4)
            T[:3, :3] = data.gyro_rotation[k]
            sigma = np.array([data.gyro_sigma[k]] * 3 + [FREE_TRANSLATION_SIGMA] * 3)
            gyro_noise: gtsam.noiseModel.Base = gtsam.noiseModel.Diagonal.Sigmas(sigma)
            if robust is not None:  # a biased or saturated gyro must not override consistent images
                gyro_noise = gtsam.noiseModel.Robust.Create(robust, gyro_noise)
            graph.add(gtsam.BetweenFactorPose3(k, k + 1, gtsam.Pose3(T), gyro_noise))
    for e in np.flatnonzero(data.use):
        i, j = int(data.edges[e, 0]), int(data.edges[e, 1])
        noise: gtsam.noiseModel.Base = _gaussian(data.measured_cov[e])
        if robust is not None:
            noise = gtsam.noiseModel.Robust.Create(robust, noise)
        graph.add(gtsam.BetweenFactorPose3(i, j, gtsam.Pose3(data.measured[e]), noise))
    return graph, values


def _solver_problem(
    poses: NDArray[np.float64], initial_error: float, final_error: float, iterations: int, config: GraphConfig
) -> str | None:
    """Why the solution cannot be kept (then the chained estimates are), or None."""
    problem = None
    if not np.isfinite(poses).all() or not np.isfinite(final_error):
        problem = "produced non-finite poses"
    elif final_error > initial_error * (1 + 1e-9) + 1e-12:
        problem = f"increased the error ({initial_error:.4g} -> {final_error:.4g})"
    elif iterations >= config.max_iterations:
        problem = f"did not converge within {config.max_iterations} iterations"
    return problem


def _finite_poses(poses: NDArray[np.float64]) -> NDArray[np.bool_]:
    """``[n]``: whether each ``[4, 4]`` pose is finite (numpy types ``all`` over axes as array-or-scalar)."""
    return cast(NDArray[np.bool_], np.isfinite(poses).all(axis=(1, 2)))


def _gaussian(cov: NDArray[np.float64]) -> gtsam.noiseModel.Gaussian:
    import gtsam

    sym = 0.5 * (cov + cov.T)
    return gtsam.noiseModel.Gaussian.Covariance(sym)


def _robust(config: GraphConfig) -> gtsam.noiseModel.mEstimator.Base | None:
    import gtsam

    if config.robust == "cauchy":
        return gtsam.noiseModel.mEstimator.Cauchy.Create(config.robust_k)
    if config.robust == "huber":
        return gtsam.noiseModel.mEstimator.Huber.Create(config.robust_k)
    return None


def _weight(m: float, config: GraphConfig) -> float:
    k = config.robust_k
    if config.robust == "cauchy":
        return 1.0 / (1.0 + (m / k) ** 2)
    if config.robust == "huber":
        return 1.0 if m <= k else k / m
    return 1.0
