"""refine on what real sensors and real configs bring: noise models from message covariances (or not), short
recordings, every valid config combination, flying pixels on real Kinect frames, the frame conversions of the
noise models."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from refine_helpers import Scene, base_trajectory, render_recording, slipping_wheel, write_raw_store
from scipy.spatial.transform import Rotation

from data_schema.geometry import invert, make_pose
from stages.refine import RefineConfig, run
from stages.refine.noise import adjoint, covariance_from_twist, to_base, to_camera
from stages.refine.quality import REFINED

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
TINY = {"downscale": 2, "icp": {"block": 2}, "kiss_icp": {"enabled": False}, "report": None}


@pytest.fixture(scope="module")
def recording() -> dict[str, np.ndarray]:
    gt = base_trajectory(8)
    rgb, depth = render_recording(Scene(), gt)
    return {"gt": gt, "rgb": rgb, "depth": depth, "wheel": slipping_wheel(gt, 1.1)}


def _refine(tmp_path: Path, raw: Path, **overrides: object):
    config = RefineConfig(raw=str(raw), out=str(tmp_path / "poses.zarr"), **{**TINY, **overrides})
    return run(config).recordings[0]


def _with_twist_covariance(raw: Path, cov: np.ndarray) -> None:
    """Add ``wheel/twist_covariance`` (as extract writes it from nav_msgs/Odometry) to a test raw store."""
    wheel = zarr.open_group(str(raw), mode="r+")["rec0"]["wheel"]
    n = wheel["stamp_ns"].shape[0]
    wheel.create_array(
        "twist_covariance",
        data=np.broadcast_to(cov, (n, 6, 6)).copy(),
        dimension_names=("wheel_sample", "twist_row", "twist_col"),
    )


@pytest.mark.parametrize("cov, word", [(np.zeros((6, 6)), "all zeros"), (np.full((6, 6), np.nan), "NaN")])
def test_an_unusable_odometry_covariance_falls_back_to_the_params_model(
    tmp_path: Path, recording: dict, cov: np.ndarray, word: str
) -> None:
    raw = write_raw_store(
        tmp_path / "raw.zarr", recording["rgb"], recording["depth"], recording["wheel"], recording["gt"]
    )
    _with_twist_covariance(raw, cov)
    out = _refine(tmp_path, raw)
    assert out.fusion.wheel_noise == "params"
    assert any("twist covariance is" in w and word in w and "refine.wheel_noise" in w for w in out.warnings), (
        out.warnings
    )


def test_a_meaningful_odometry_covariance_is_used(tmp_path: Path, recording: dict) -> None:
    raw = write_raw_store(
        tmp_path / "raw.zarr", recording["rgb"], recording["depth"], recording["wheel"], recording["gt"]
    )
    _with_twist_covariance(raw, np.diag([1e-3, 1e-3, 1e6, 1e6, 1e6, 3e-2]))  # a Husky's diff-drive controller
    out = _refine(tmp_path, raw)
    assert out.fusion.wheel_noise == "message covariance"
    assert not any("twist covariance" in w for w in out.warnings)
    assert (out.pairs.status[(out.pairs.edges[:, 1] - out.pairs.edges[:, 0]) == 1] == REFINED).all()


def test_a_recording_shorter_than_delta_max_is_refined_with_a_warning(tmp_path: Path, recording: dict) -> None:
    raw = write_raw_store(
        tmp_path / "raw.zarr", recording["rgb"][:4], recording["depth"][:4], recording["wheel"][:4], recording["gt"][:4]
    )
    out = _refine(tmp_path, raw)
    assert ((out.pairs.edges[:, 1] - out.pairs.edges[:, 0]) == 1).all()  # no gap pairs
    assert any("not more than delta_max=6" in w for w in out.warnings), out.warnings
    assert np.isfinite(out.trajectories["refined"]).all()


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides",
    [
        {"polish": False, "downscale": 1},  # crashed before: no clouds for the retry
        {"polish": False, "downscale": 1, "gate": {"geometric_retry": False}},
        {"polish": False, "fine_iterations": []},
        {"method": "icp_point_to_plane"},
        {"graph": {"fusion": "chain"}},
        {"starts": ["identity"]},
    ],
)
def test_every_valid_config_runs_with_gap_pairs(tmp_path: Path, recording: dict, overrides: dict) -> None:
    raw = write_raw_store(
        tmp_path / "raw.zarr", recording["rgb"], recording["depth"], recording["wheel"], recording["gt"]
    )
    out = _refine(tmp_path, raw, **{**overrides, "delta_max": 3})
    if (overrides.get("graph") or {}).get("fusion") != "chain":
        assert ((out.pairs.edges[:, 1] - out.pairs.edges[:, 0]) == 3).any()
    assert np.isfinite(out.trajectories["refined"]).all()


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"graph": {"fusion": "chain", "gaps": [3]}}, "needs graph.fusion: factor_graph"),
        ({"starts": ["prior", "prior"]}, "duplicates"),
        ({"starts": []}, "at least 1"),
        ({"fine_iterations": [0]}, "positive"),
        ({"depth_min": 3.0, "depth_trunc": 2.0}, "must be below"),
        ({"gate": {"prior_tail": 0.0}}, "greater than 0"),
    ],
)
def test_impossible_configs_are_refused_at_load(overrides: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        RefineConfig(**overrides)


def test_flying_pixels_on_real_frames_are_the_misaligned_ones() -> None:
    """7-Scenes Kinect frames 600 -> 604 moved by their reference poses: the readings the filter drops miss the
    target far more often than the ones it keeps (they lie between foreground and background)."""
    folder = REAL / "7scenes_redkitchen" / "data"
    if not folder.exists():
        pytest.skip(f"real recordings not found at {folder}")
    import cv2

    from stages.refine.frames import remove_flying_pixels

    depth = [
        cv2.imread(str(folder / f"frame-{k:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
        for k in (600, 604)
    ]
    depth = [np.where(d >= 65.535, 0, d) for d in depth]
    poses = [np.loadtxt(folder / f"frame-{k:06d}.pose.txt") for k in (600, 604)]
    T = invert(poses[1]) @ poses[0]
    K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    kept = remove_flying_pixels(depth[0], 0.04)
    dropped = (depth[0] > 0) & (kept == 0)
    assert 0.001 < dropped.mean() < 0.1  # a thin rim, not the image

    def miss_rate(mask: np.ndarray) -> float:
        v, u = np.nonzero(mask)
        z = depth[0][v, u]
        p = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1) @ T[:3, :3].T + T[:3, 3]
        uu, vv = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
        ok = (uu >= 0) & (uu <= 639) & (vv >= 0) & (vv <= 479)
        zt = depth[1][np.rint(vv[ok]).astype(int), np.rint(uu[ok]).astype(int)]
        on = zt > 0
        return float((np.abs(zt[on] - p[ok][on, 2]) > 0.05).mean())

    assert miss_rate(dropped) > 3 * miss_rate(kept > 0)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=6, max_size=6), st.lists(st.floats(-0.5, 0.5), min_size=6, max_size=6))
def test_noise_models_move_between_frames_like_the_poses(extrinsic: list[float], x: list[float]) -> None:
    """T_ci_cj = inv(E) T_bi_bj E: a right perturbation Exp(x) of the base motion is Exp(Ad_inv(E) x) of the
    camera's."""
    E = make_pose(Rotation.from_rotvec(extrinsic[:3]).as_matrix(), extrinsic[3:])
    xi = np.asarray(x) * 1e-4
    T_b = make_pose(Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix(), [0.2, 0.1, -0.05])

    def exp(v: np.ndarray) -> np.ndarray:
        return make_pose(Rotation.from_rotvec(v[:3]).as_matrix(), v[3:])  # first order in v is all we compare

    perturbed_camera = invert(E) @ (T_b @ exp(xi)) @ E
    camera = invert(E) @ T_b @ E
    expected = invert(camera) @ perturbed_camera
    got = exp(adjoint(invert(E)) @ xi)
    np.testing.assert_allclose(expected, got, atol=1e-7)
    cov = np.diag(np.arange(1.0, 7.0))
    np.testing.assert_allclose(to_base(to_camera(cov, E), E), cov, atol=1e-9)


def test_twist_covariance_integrates_and_refuses_what_is_not_meaningful() -> None:
    S = np.diag([1e-3, 2e-3, 3e-3, 4e-3, 5e-3, 6e-3])
    cov = covariance_from_twist(S, 0.1, 0.02)
    np.testing.assert_allclose(np.diag(cov), np.array([4e-3, 5e-3, 6e-3, 1e-3, 2e-3, 3e-3]) * 0.02 * 0.1)
    assert covariance_from_twist(np.zeros((6, 6)), 0.1, 0.02) is None
    assert covariance_from_twist(np.full((6, 6), np.nan), 0.1, 0.02) is None
    unknown = S.copy()
    unknown[0, 0] = -1
    assert covariance_from_twist(unknown, 0.1, 0.02) is None
    assert covariance_from_twist(-S, 0.1, 0.02) is None


def test_alignment_residual_prefers_the_true_motion_on_real_frames() -> None:
    """The GT-free measure of the report: on real Kinect frames (7-Scenes 600 -> 606) the reference motion aligns
    better than the same motion 1 cm or 1 deg off, and a frame aligns perfectly with itself."""
    folder = REAL / "7scenes_redkitchen" / "data"
    if not folder.exists():
        pytest.skip(f"real recordings not found at {folder}")
    import cv2

    from stages.refine.alignment import pair_residual
    from stages.refine.frames import to_grey

    def load(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = cv2.imread(str(folder / f"frame-{k:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
        rgb = cv2.cvtColor(cv2.imread(str(folder / f"frame-{k:06d}.color.jpg")), cv2.COLOR_BGR2RGB)
        return np.where(d >= 65.535, 0, d), to_grey(rgb), np.loadtxt(folder / f"frame-{k:06d}.pose.txt")

    (d0, g0, P0), (d1, g1, P1) = load(600), load(606)
    K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    true = invert(P1) @ P0
    best = pair_residual(d0, g0, d1, g1, K, true)
    shifted = true.copy()
    shifted[0, 3] += 0.01
    turned = make_pose(Rotation.from_euler("y", 1.0, degrees=True).as_matrix(), [0, 0, 0]) @ true
    for wrong in (shifted, turned):
        r = pair_residual(d0, g0, d1, g1, K, wrong)
        assert r.depth_m > 1.3 * best.depth_m
    assert pair_residual(d0, g0, d0, g0, K, np.eye(4)).depth_m == 0.0
    assert 0.5 < best.overlap <= 1.0


@pytest.mark.slow
def test_a_factor_graph_that_does_not_converge_is_reported_and_the_chain_kept(tmp_path: Path, recording: dict) -> None:
    import json

    raw = write_raw_store(
        tmp_path / "raw.zarr", recording["rgb"], recording["depth"], recording["wheel"], recording["gt"]
    )
    out = _refine(tmp_path, raw, graph={"max_iterations": 1}, report=str(tmp_path / "report"))
    assert not out.fusion.converged
    assert any("did not converge within 1 iterations" in w and "chained estimates were kept" in w for w in out.warnings)
    fusion = json.loads((tmp_path / "report" / "refine.json").read_text())["recordings"]["rec0"]["fusion"]
    assert fusion["converged"] is False and "did not converge" in fusion["message"]
    # the chain of this run's consecutive motions (accepted estimate, else the prior), composed in the base frame
    E = out.camera.T_base_camera
    steps = {int(i): m for (i, j), m in zip(out.pairs.edges, out.pairs.motion, strict=True) if j == i + 1}
    chained = [recording["wheel"][0]]
    for k in range(len(steps)):
        chained.append(chained[-1] @ E @ invert(steps[k]) @ invert(E))
    np.testing.assert_allclose(out.trajectories["refined"], np.stack(chained), atol=1e-9)


def _isolated_frame_graph(twist_cov: np.ndarray | None) -> tuple[object, np.ndarray, np.ndarray]:
    """A bumpy 9-frame drive with slipping wheels (5 % over-count) and exact gyro and RGB-D estimates, except that
    both pairs of frame 4 fell back (no estimate), as on soil where the images of a frame fail: the graph the
    refine stage builds for it (wheel covariances from the messages or the params, gyro and gap factors)."""
    from data_schema.camera import Camera
    from stages.refine.config import GraphConfig, ImuConfig
    from stages.refine.factor_graph import GraphInput, optimise
    from stages.refine.noise import gyro_rotation_sigma
    from stages.refine.run import RecordingInput, _wheel_covariances

    n, isolated = 9, 4
    gt = base_trajectory(n, step=0.027)
    wheel = slipping_wheel(gt, 1.05)
    stamps = np.arange(n, dtype=np.int64) * 66_666_667
    rec = RecordingInput("rec0", Camera(np.eye(3), 2, 2, np.eye(4)), stamps, wheel, gt, None)
    if twist_cov is not None:  # one message per frame, as the simulator and a diff-drive controller publish them
        rec.wheel_stamp_ns, rec.wheel_twist_cov = stamps, np.broadcast_to(twist_cov, (n, 6, 6)).copy()
    config = RefineConfig()
    wheel_cov, _ = _wheel_covariances(rec, config)
    edges = [(i, i + 1) for i in range(n - 1)] + [(0, 6), (2, 8)]
    use = np.array([isolated not in (i, j) or j - i > 1 for i, j in edges])
    measured = np.stack([invert(gt[i]) @ gt[j] for i, j in edges])
    tight = np.diag([np.radians(0.05) ** 2] * 3 + [0.0005**2] * 3)
    steps = np.stack([invert(gt[k]) @ gt[k + 1] for k in range(n - 1)])
    gyro_sigma = np.full(n - 1, gyro_rotation_sigma(1 / 15, ImuConfig()))
    data = GraphInput(
        n,
        wheel,
        wheel_cov,
        steps[:, :3, :3].copy(),
        gyro_sigma,
        np.array(edges, np.int32),
        measured,
        np.stack([tight] * len(edges)),
        use,
    )
    result = optimise(data, GraphConfig())
    assert result.converged, result.message
    return result, gt, wheel


@pytest.mark.parametrize(
    "twist_cov",
    [np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-4]), None],  # the simulator's planar odometry messages; params model
    ids=["message covariance", "params"],
)
def test_a_frame_whose_pairs_all_fell_back_stays_within_the_wheel_noise(twist_cov: np.ndarray | None) -> None:
    """Planar odometry publishes height, roll and pitch as unknown (1e6): taken as is, a frame without RGB-D
    estimates floated in height between two nearly parallel along-track constraints (0.1-2.5 m outliers on the
    simulated field). Every refined step must stay within 3 sigma of the wheel step's own noise model."""
    from stages.refine.config import WheelNoise
    from stages.refine.noise import wheel_covariance

    result, gt, wheel = _isolated_frame_graph(twist_cov)
    poses = result.poses  # type: ignore[attr-defined]  # GraphResult
    assert abs(poses[4, 2, 3] - gt[4, 2, 3]) < 0.01  # was 1.17 m with the messages' unknown height taken as free
    for k in range(len(gt) - 1):
        error = invert(invert(gt[k]) @ gt[k + 1]) @ invert(poses[k]) @ poses[k + 1]
        # the wheel step's own noise model (params): what the wheels alone would be trusted to
        bound = 3 * np.sqrt(np.trace(wheel_covariance(invert(wheel[k]) @ wheel[k + 1], 1 / 15, WheelNoise())[3:, 3:]))
        assert np.linalg.norm(error[:3, 3]) < bound < 0.1, (k, error[:3, 3], bound)


def test_planar_motion_constrains_only_what_the_messages_leave_unknown() -> None:
    from stages.refine.config import WheelNoise
    from stages.refine.noise import with_planar_motion

    step = make_pose(np.eye(3), [0.027, 0.0, 0.0])
    noise = WheelNoise()
    unknown = np.diag([1e3, 1e3, 1e-6, 1e-6, 1e-6, 1e3])  # planar odometry: roll, pitch, z unknown
    fused = np.sqrt(np.diag(with_planar_motion(unknown, step, noise)))
    tilt = np.radians(noise.rotation_floor_deg + noise.unobserved_rotation_per_m_deg * 0.027)
    vertical = noise.translation_floor + noise.unobserved_translation_per_m * 0.027
    np.testing.assert_allclose(fused[[0, 1, 5]], [tilt, tilt, vertical], rtol=1e-3)
    np.testing.assert_allclose(fused[2:5], 1e-3, rtol=1e-3)  # observed axes kept
    observed = np.diag([1e-8] * 6)  # 3-D odometry that does observe them keeps its own, tighter values
    np.testing.assert_allclose(np.diag(with_planar_motion(observed, step, noise)), 1e-8, rtol=0.01)


def test_a_frame_without_depth_keeps_the_wheel_height_with_planar_odometry_messages(
    tmp_path: Path, recording: dict
) -> None:
    """End to end: frame 3 has no depth (both its pairs fall back, status 'input') and the odometry messages mark
    height, roll and pitch unknown, as planar odometry does; the refined frame 3 stays within the wheel noise of
    its neighbours instead of floating."""
    depth = recording["depth"].copy()
    depth[3] = 0
    raw = write_raw_store(tmp_path / "raw.zarr", recording["rgb"], depth, recording["wheel"], recording["gt"])
    _with_twist_covariance(raw, np.diag([1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-4]))
    out = _refine(tmp_path, raw)
    assert out.fusion.wheel_noise == "message covariance"
    refined, gt = out.trajectories["refined"], recording["gt"]
    consecutive = (out.pairs.edges[:, 1] - out.pairs.edges[:, 0]) == 1
    assert set(out.pairs.edges[consecutive & (out.pairs.status != REFINED), 0]) >= {2, 3}
    noise = RefineConfig().wheel_noise  # one wheel step's height sigma (~4 mm): was 13 mm off, 0.4 mm now
    sigma = noise.translation_floor + noise.unobserved_translation_per_m * np.linalg.norm(gt[3, :3, 3] - gt[2, :3, 3])
    assert abs(refined[3, 2, 3] - gt[3, 2, 3]) < sigma, refined[:, 2, 3] - gt[:, 2, 3]
