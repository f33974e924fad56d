"""From frame-pair motions to a trajectory: a chain of consecutive motions, or an Open3D pose graph.

The pose graph has one node per frame (``T_c0_ck``, camera k in camera 0) and an edge per frame pair
(``T_cj_ci``, Open3D's source -> target convention): consecutive edges are "certain" (an accepted
estimate, or the prior where the gate fell back, with a lower weight); accepted gap edges (i, i+k) are
"uncertain" loop edges that Open3D's line process may prune when they disagree with the rest. The gap
edges (from every ``gap_stride``-th frame) tie frames directly to the ones delta_max away, so the relative
poses over the gaps the sequences use no longer accumulate the errors of chaining: on the simulator's
field preset the median RPE over 6 frames is ~1.1-1.5 mm for the chain, ~0.2-0.4 mm for the graph
(benchmarks/bench_refine.py --compare-fusion).

Open3D's solver is dense (cubic in the node count: 360 nodes ~0.8 s), so long recordings are optimised
in overlapping windows; each consecutive motion is taken from the window in which it lies most central.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from data_schema.geometry import invert
from stages.refine.config import GraphConfig

WINDOW = 120
OVERLAP = 30


def chain(consecutive: NDArray[np.float64]) -> NDArray[np.float64]:
    """Camera poses ``T_c0_ck`` from the consecutive motions ``T_c(k+1)_ck`` ([n-1, 4, 4])."""
    poses = np.empty((len(consecutive) + 1, 4, 4))
    poses[0] = np.eye(4)
    for k, T in enumerate(consecutive):
        poses[k + 1] = poses[k] @ invert(T)
    return poses


def fuse(
    n_frames: int,
    edges: NDArray[np.int32],
    motions: NDArray[np.float64],
    accepted: NDArray[np.bool_],
    config: GraphConfig,
    fusion: str,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """``(T_c0_ck [n, 4, 4], pruned [edges])``. Every consecutive pair must have an edge (estimate or prior)."""
    gaps = edges[:, 1] - edges[:, 0]
    consecutive = np.full((max(n_frames - 1, 0), 4, 4), np.nan)
    consecutive_ok = np.zeros(max(n_frames - 1, 0), dtype=bool)
    for e in np.flatnonzero(gaps == 1):
        consecutive[edges[e, 0]] = motions[e]
        consecutive_ok[edges[e, 0]] = accepted[e]
    if np.isnan(consecutive).any():
        missing = int(np.flatnonzero(np.isnan(consecutive).any(axis=(1, 2)))[0])
        raise ValueError(f"no motion for the consecutive pair {missing} -> {missing + 1}")
    pruned = np.zeros(len(edges), dtype=bool)
    loops = np.flatnonzero((gaps > 1) & accepted)
    if fusion == "chain" or len(loops) == 0 or n_frames < 3:
        return chain(consecutive), pruned
    fused = consecutive.copy()
    best_margin = np.full(len(consecutive), -1.0)
    kept = np.zeros(len(edges), dtype=bool)
    for start in _window_starts(n_frames):
        stop = min(n_frames, start + WINDOW)
        inside = (edges[:, 0] >= start) & (edges[:, 1] < stop)
        window_loops = loops[inside[loops]]
        rel, window_pruned = _optimise(consecutive[start : stop - 1], consecutive_ok[start : stop - 1],
                                       edges[window_loops] - start, motions[window_loops], config)
        pruned[window_loops[window_pruned]] = True
        kept[window_loops[~window_pruned]] = True
        for k in range(start, stop - 1):
            # distance to the nearest window border that is not the recording's own end
            margin = min(k - start if start > 0 else np.inf, stop - 2 - k if stop < n_frames else np.inf)
            if margin > best_margin[k]:
                best_margin[k] = margin
                fused[k] = rel[k - start]
    # An edge pruned in one window may survive in another: it counts as pruned only when no window kept it.
    return chain(fused), pruned & ~kept


def _window_starts(n_frames: int) -> list[int]:
    if n_frames <= WINDOW:
        return [0]
    step = WINDOW - OVERLAP
    starts = list(range(0, n_frames - WINDOW, step))
    starts.append(n_frames - WINDOW)
    return starts


def _optimise(consecutive: NDArray[np.float64], consecutive_ok: NDArray[np.bool_],
              loop_edges: NDArray[np.int32], loop_motions: NDArray[np.float64],
              config: GraphConfig) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Optimise one window; returns its consecutive motions after optimisation and which loop edges were pruned."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    good = _information(config.sigma_translation, config.sigma_rotation_deg)
    weak = _information(config.fallback_sigma_translation, config.fallback_sigma_rotation_deg)
    graph = reg.PoseGraph()
    for pose in chain(consecutive):
        graph.nodes.append(reg.PoseGraphNode(pose))
    for k, T in enumerate(consecutive):
        graph.edges.append(reg.PoseGraphEdge(k, k + 1, T, good if consecutive_ok[k] else weak, uncertain=False))
    for (i, j), T in zip(loop_edges, loop_motions, strict=True):
        graph.edges.append(reg.PoseGraphEdge(int(i), int(j), T, good, uncertain=True))
    option = reg.GlobalOptimizationOption(
        max_correspondence_distance=config.prune_distance, edge_prune_threshold=0.25,
        preference_loop_closure=1.0, reference_node=0,
    )
    previous = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    finally:
        o3d.utility.set_verbosity_level(previous)
    poses = np.stack([np.asarray(node.pose) for node in graph.nodes])
    rel = np.stack([invert(poses[k + 1]) @ poses[k] for k in range(len(poses) - 1)])
    kept = {(e.source_node_id, e.target_node_id) for e in graph.edges if e.uncertain}
    pruned = np.array([(int(i), int(j)) not in kept for i, j in loop_edges], dtype=bool)
    return rel, pruned


def _information(sigma_t: float, sigma_r_deg: float) -> NDArray[np.float64]:
    """Open3D's 6x6 edge information, rotation first: diag(1/sigma_r^2 x3, 1/sigma_t^2 x3)."""
    return np.diag([1.0 / np.radians(sigma_r_deg) ** 2] * 3 + [1.0 / sigma_t**2] * 3)
