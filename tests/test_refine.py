"""croptrail refine: known motions are recovered, the gate falls back where it must, bad inputs give clear
errors or warnings, kiss-icp aborts are survived, and the poses store, report and TUM files are sound.

Frames are tiny (160x128) noise-free renders of an analytic scene (tests/refine_helpers.py), so the tests
use ``icp.block 2`` and ``downscale 2`` (the defaults are sized for 640x480).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from refine_helpers import (
    T_BASE_CAMERA,
    K,
    Scene,
    base_trajectory,
    camera_motion_errors,
    gyro_samples,
    render_recording,
    slipping_wheel,
    write_raw_store,
)
from typer.testing import CliRunner

from data_schema import CroptrailError, StoreError, open_store
from data_schema.geometry import invert, make_pose, read_tum, relative_camera_motion
from data_schema.provenance import raw_fingerprint
from stages.refine import RefineConfig, RefineError, run
from stages.refine.factor_graph import GraphInput, optimise
from stages.refine.imu import camera_rotation, integrate_gyro
from stages.refine.metrics import ate, rpe
from stages.refine.quality import (
    FALLBACK_INPUT,
    FALLBACK_JUMP,
    FALLBACK_QUALITY,
    FLAG_IMU,
    FLAG_NO_WHEEL,
    REFINED,
    STATUS_NAMES,
    Quality,
    decide,
)

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
FRAMES = 8
#: Settings for 160x128 frames (the defaults are sized for 640x480).
TINY = {"downscale": 2, "icp": {"block": 2}}


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene()


@pytest.fixture(scope="module")
def recording(scene: Scene) -> dict[str, np.ndarray]:
    gt = base_trajectory(FRAMES)
    rgb, depth = render_recording(scene, gt)
    return {"gt": gt, "rgb": rgb, "depth": depth, "wheel": slipping_wheel(gt, 1.1)}


def refine(tmp_path: Path, raw: Path, **overrides: object):
    settings: dict = {**TINY, "kiss_icp": {"enabled": False}, "report": None}
    settings.update(overrides)
    config = RefineConfig(raw=str(raw), out=str(tmp_path / "poses.zarr"), **settings)
    summary = run(config)
    return summary, summary.recordings[0]


def consecutive(out) -> np.ndarray:
    return (out.pairs.edges[:, 1] - out.pairs.edges[:, 0]) == 1


# ----------------------------------------------------------------------------------------- accuracy


@pytest.mark.slow
def test_known_motion_is_recovered_from_a_slipping_wheel(tmp_path: Path, recording: dict) -> None:
    raw = write_raw_store(
        tmp_path / "raw.zarr",
        recording["rgb"],
        recording["depth"],
        recording["wheel"],
        recording["gt"],
        imu=gyro_samples(recording["gt"]),
    )
    summary, out = refine(tmp_path, raw)
    assert (out.pairs.status == REFINED).all(), out.warnings
    refined = out.trajectories["refined"]
    np.testing.assert_allclose(refined[0], recording["wheel"][0], atol=1e-12)  # T_odom_base, anchored like the wheel
    for gap in (1, 6):
        t_err, r_err = camera_motion_errors(refined, recording["gt"], gap)
        wheel_err, _ = camera_motion_errors(recording["wheel"], recording["gt"], gap)
        assert t_err.max() <= 1e-3 and r_err.max() <= 0.1, (gap, t_err, r_err)
        assert np.median(t_err) < 0.25 * np.median(wheel_err)
    assert out.metrics["gate"]["wrong_accept_rate"] == 0.0
    assert not out.pairs.flags.any(), "a correct estimate must not contradict the (consistent) gyro"
    assert summary.pairs_per_second > 0


@pytest.mark.slow
@pytest.mark.parametrize("method", ["point_to_plane", "icp_point_to_plane", "colored_icp"])
def test_other_methods_recover_the_motion(tmp_path: Path, recording: dict, method: str) -> None:
    raw = write_raw_store(
        tmp_path / "raw.zarr", recording["rgb"], recording["depth"], recording["wheel"], recording["gt"]
    )
    _, out = refine(tmp_path, raw, method=method, graph={"fusion": "chain"})
    t_err, r_err = camera_motion_errors(out.trajectories["refined"], recording["gt"], 1)
    assert (out.pairs.status == REFINED).mean() >= 0.8
    assert np.median(t_err) <= 1e-3 and np.median(r_err) <= 0.1, (method, t_err, r_err)


@pytest.mark.real
def test_real_frame_moved_by_a_known_transform_is_recovered(tmp_path: Path) -> None:
    """A real TUM RGB-D frame, re-rendered from its own depth after a known camera motion (z-buffered splat)."""
    folder = REAL / "tum_single_frame"
    if not folder.exists():
        pytest.skip(f"{folder} is absent (real test data lives beside the project, see ../shared/data/real/README.md)")
    import cv2

    rgb = cv2.cvtColor(cv2.imread(str(folder / "TUM_color.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    depth = cv2.imread(str(folder / "TUM_depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 5000.0  # TUM: 5000/m
    Kt = np.array([[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])  # fr3 Kinect
    T = make_pose(np.asarray(_rotation_deg([0.6, -0.8, 0.5])), [0.02, -0.01, 0.015])  # T_c1_c0
    rgb1, depth1 = _splat(rgb, depth, Kt, T)
    depth_mm = np.stack([np.round(depth * 1000), np.round(depth1 * 1000)]).astype(np.uint16)
    E = np.eye(4)
    gt = np.stack([np.eye(4), invert(T)])  # T_odom_base with base = camera: Eq. 1 gives back T
    wheel = np.stack([np.eye(4), invert(make_pose(_rotation_deg([0.3, -0.4, 0.2]), [0.026, -0.006, 0.012]))])
    raw = write_raw_store(
        tmp_path / "raw.zarr", np.stack([rgb, rgb1]), depth_mm, wheel, gt, K_matrix=Kt, T_base_camera=E
    )
    _, out = refine(tmp_path, raw, downscale=4, icp={"block": 4})  # 640x480: the stage's defaults
    assert out.pairs.status[0] == REFINED, out.warnings
    est = relative_camera_motion(E, out.trajectories["refined"][0], out.trajectories["refined"][1])
    err = invert(T) @ est
    assert np.linalg.norm(err[:3, 3]) <= 1e-3
    assert np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))) <= 0.1


# ------------------------------------------------------------------------------------ gate and inputs


def test_gate_falls_back_on_a_corrupted_pair(tmp_path: Path, recording: dict) -> None:
    rgb, depth = recording["rgb"].copy(), recording["depth"].copy()
    rng = np.random.default_rng(1)
    depth[4] = np.roll(depth[4], 37, axis=1)  # depth and colour of another place: geometry says nothing coherent
    depth[4] = (depth[4] + rng.integers(-60, 60, depth[4].shape)).astype(np.uint16)
    rgb[4] = rng.integers(0, 256, rgb[4].shape, dtype=np.uint8)
    raw = write_raw_store(tmp_path / "raw.zarr", rgb, depth, recording["wheel"], recording["gt"])
    _, out = refine(tmp_path, raw, graph={"fusion": "chain"})
    touching = (out.pairs.edges[:, 0] == 4) | (out.pairs.edges[:, 1] == 4)
    assert (out.pairs.status[touching] != REFINED).all(), out.pairs.status
    assert (out.pairs.status[~touching] == REFINED).all()
    np.testing.assert_allclose(
        out.pairs.motion[touching], out.pairs.prior[touching]
    )  # the fallback is the prior itself
    assert out.metrics["gate"]["wrong_accepts"] == 0


def test_a_frame_without_valid_depth_falls_back_with_a_warning(tmp_path: Path, recording: dict) -> None:
    depth = recording["depth"].copy()
    depth[3] = 0
    raw = write_raw_store(tmp_path / "raw.zarr", recording["rgb"], depth, recording["wheel"], recording["gt"])
    _, out = refine(tmp_path, raw)
    touching = (out.pairs.edges[:, 0] == 3) | (out.pairs.edges[:, 1] == 3)
    assert (out.pairs.status[touching] == FALLBACK_INPUT).all()
    assert any("frame 3 has valid depth on only 0.0 %" in w for w in out.warnings), out.warnings
    assert np.isfinite(out.trajectories["refined"]).all()


def test_a_blank_frame_falls_back_with_a_warning(tmp_path: Path, recording: dict) -> None:
    rgb = recording["rgb"].copy()
    rgb[5] = 255  # saturated by glare
    raw = write_raw_store(tmp_path / "raw.zarr", rgb, recording["depth"], recording["wheel"], recording["gt"])
    _, out = refine(tmp_path, raw)
    touching = (out.pairs.edges[:, 0] == 5) | (out.pairs.edges[:, 1] == 5)
    assert (out.pairs.status[touching] == FALLBACK_INPUT).all()
    assert any("frame 5 is blank or textureless" in w for w in out.warnings), out.warnings


def test_a_jump_larger_than_the_prior_allows_is_rejected(tmp_path: Path, scene: Scene) -> None:
    """The robot is kicked 6 cm sideways between frames 3 and 4; the wheels do not notice."""
    gt = base_trajectory(FRAMES)
    gt[4:, 1, 3] += 0.06
    rgb, depth = render_recording(scene, gt)
    wheel = base_trajectory(FRAMES)
    raw = write_raw_store(tmp_path / "raw.zarr", rgb, depth, wheel, gt)
    _, out = refine(tmp_path, raw, graph={"fusion": "chain"})
    k = int(np.flatnonzero((out.pairs.edges[:, 0] == 3) & (out.pairs.edges[:, 1] == 4))[0])
    assert out.pairs.status[k] in (FALLBACK_JUMP, FALLBACK_QUALITY)
    if out.pairs.status[k] == FALLBACK_JUMP:
        assert any("further from the prior than its noise model allows" in w and "3->4" in w for w in out.warnings), (
            out.warnings
        )
    np.testing.assert_allclose(out.pairs.motion[k], out.pairs.prior[k])


def test_gate_decisions() -> None:
    from stages.refine.config import GateConfig
    from stages.refine.quality import prior_bound

    gate = GateConfig()
    bound = prior_bound(gate.prior_tail)
    assert 7.0 < bound < 8.0  # chi-square, 6 dof, tail 1e-9
    good, prior = Quality(0.9, 0.002, 0.02, 1.0), Quality(0.9, 0.004, 0.03, 2.0)
    assert decide(good, prior, 1.0, gate) == REFINED
    assert decide(good, prior, bound + 0.1, gate) == FALLBACK_JUMP  # beyond the prior's noise model
    assert decide(good, prior, float("nan"), gate) == REFINED  # no noise model to compare with
    assert decide(prior, good, 1.0, gate) == FALLBACK_QUALITY  # explains the images worse
    assert decide(Quality(0.1, 0.01, 0.1, 1.0), prior, 0.0, gate) == FALLBACK_QUALITY  # low fitness
    assert decide(good, prior, 100.0, gate, use_prior=False) == REFINED  # no wheel: fitness alone
    assert STATUS_NAMES[REFINED] == "refined"


def test_a_recording_without_wheel_odometry_is_refined_from_identity(tmp_path: Path, recording: dict) -> None:
    wheel = np.full_like(recording["wheel"], np.nan)
    raw = write_raw_store(tmp_path / "raw.zarr", recording["rgb"], recording["depth"], wheel, recording["gt"])
    _, out = refine(tmp_path, raw, graph={"fusion": "chain"})
    assert any("no wheel odometry" in w for w in out.warnings), out.warnings
    assert (out.pairs.flags & FLAG_NO_WHEEL).all()
    assert out.prior_kind == "identity"
    refined = out.trajectories["refined"]
    assert np.isfinite(refined).all()
    t_err, _ = camera_motion_errors(refined, recording["gt"], 1)
    assert np.median(t_err[out.pairs.status[consecutive(out)] == REFINED]) <= 1e-3  # 2 cm steps found from identity
    store = open_store(tmp_path / "poses.zarr", "poses")
    assert np.isnan(store.group("rec0")["wheel"][:]).all()  # the wheel stays what it was: absent


def test_imu_disagreement_is_flagged(tmp_path: Path, recording: dict) -> None:
    stamps, rates = gyro_samples(recording["gt"], bias=np.radians(20.0))  # a gyro off by 20 deg/s
    raw = write_raw_store(
        tmp_path / "raw.zarr",
        recording["rgb"],
        recording["depth"],
        recording["wheel"],
        recording["gt"],
        imu=(stamps, rates),
    )
    _, out = refine(tmp_path, raw, imu={"prior": False})
    assert (out.pairs.flags[consecutive(out)] & FLAG_IMU).all()
    assert any("away from the gyro" in w for w in out.warnings)
    assert out.metrics["cross_checks"]["imu"]["flagged_pairs"] == len(out.pairs.edges)


def test_a_raw_store_that_fails_validation_is_refused_clearly(tmp_path: Path, recording: dict) -> None:
    raw = write_raw_store(
        tmp_path / "raw.zarr", recording["rgb"], recording["depth"], recording["wheel"], recording["gt"]
    )
    shutil.rmtree(raw / "rec0" / "depth")
    with pytest.raises(StoreError, match=r"raw.zarr/rec0: the required array 'depth' is missing"):
        refine(tmp_path, raw)
    with pytest.raises(StoreError, match="no store at"):
        refine(tmp_path, tmp_path / "nowhere.zarr")
    assert not (tmp_path / "poses.zarr").exists()


def test_broken_calibration_is_refused(tmp_path: Path, recording: dict) -> None:
    raw = write_raw_store(
        tmp_path / "raw.zarr",
        recording["rgb"],
        recording["depth"],
        recording["wheel"],
        recording["gt"],
        K_matrix=np.zeros((3, 3)),
    )
    with pytest.raises(RefineError, match="non-positive focal lengths"):
        refine(tmp_path, raw)


# ----------------------------------------------------------------------------------- kiss-icp guard


@pytest.mark.slow
def test_kiss_icp_abort_is_survived_and_reported(
    tmp_path: Path, recording: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    import stages.refine.kiss

    aborting = (sys.executable, "-c", "import os, sys; print('frame 0', file=sys.stderr); os.abort()")
    monkeypatch.setattr(stages.refine.kiss, "WORKER_COMMAND", aborting)  # a C++ abort, as kiss-icp's SOPHUS_ENSURE
    raw = write_raw_store(
        tmp_path / "raw.zarr", recording["rgb"], recording["depth"], recording["wheel"], recording["gt"]
    )
    report = tmp_path / "report"
    _, out = refine(tmp_path, raw, kiss_icp={"enabled": True}, report=str(report))
    assert out.kiss.result is not None and out.kiss.result.status == "aborted" and out.kiss.result.frames_done == 1
    assert "kiss_icp" not in out.trajectories and (out.pairs.status == REFINED).all()
    assert any("kiss-icp aborted (SIGABRT) after 1 frames" in w for w in out.warnings)
    group = open_store(tmp_path / "poses.zarr", "poses").group("rec0")
    assert "kiss_icp" not in group and group.attrs["kiss_icp"]["status"] == "aborted"
    checks = json.loads((report / "refine.json").read_text())["recordings"]["rec0"]["cross_checks"]
    assert checks["kiss_icp"]["status"] == "aborted"


# -------------------------------------------------------------------------------- store, report, TUM


@pytest.mark.slow
def test_poses_store_report_and_tum_round_trip(tmp_path: Path, recording: dict) -> None:
    raw = write_raw_store(
        tmp_path / "raw.zarr",
        recording["rgb"],
        recording["depth"],
        recording["wheel"],
        recording["gt"],
        imu=gyro_samples(recording["gt"]),
    )
    report = tmp_path / "report"
    _, out = refine(tmp_path, raw, report=str(report), kiss_icp={"enabled": True, "stride": 2})
    store = open_store(tmp_path / "poses.zarr", "poses")  # validates against the contract
    group = store.group("rec0")
    assert set(group.array_keys()) >= {"stamp_ns", "wheel", "refined", "gt", "kiss_icp"}
    assert group.attrs["status_names"] == list(STATUS_NAMES) and group.attrs["kiss_icp"]["status"] == "ok"
    assert store.provenance["extract_run"] == raw_fingerprint(open_store(raw, "raw"))
    np.testing.assert_array_equal(group["refined"][:], out.trajectories["refined"])
    np.testing.assert_array_equal(group["pair/status"][:], out.pairs.status)
    assert group["pair/source"].shape == group["pair/motion"].shape[:1] == (len(out.pairs.edges),)
    gt_stored = group["gt"][:]
    np.testing.assert_array_equal(gt_stored, recording["gt"])
    metrics = json.loads((report / "refine.json").read_text())
    rec = metrics["recordings"]["rec0"]
    assert rec["reference"] == "gt" and set(rec["sources"]) == {"wheel", "refined", "kiss_icp"}
    for gap in ("1", "6"):
        assert set(rec["sources"]["refined"]["rpe"][gap]["translation_m"]) >= {"mean", "median", "p95"}
    assert rec["sources"]["refined"]["ate_m"]["rmse"] < rec["sources"]["wheel"]["ate_m"]["rmse"]
    assert (report / "plots" / "rec0_trajectories.png").stat().st_size > 10_000
    assert (report / "plots" / "rec0_pair_errors.png").stat().st_size > 10_000
    for source in ("wheel", "refined", "kiss_icp", "gt"):
        stamps, poses = read_tum(report / "tum" / "rec0" / f"{source}.tum")
        np.testing.assert_array_equal(stamps, group["stamp_ns"][:])
        np.testing.assert_allclose(poses, group[source][:], atol=2e-8)
    # a second run replaces both outputs atomically
    refine(tmp_path, raw, report=str(report))
    assert "kiss_icp" not in open_store(tmp_path / "poses.zarr", "poses").group("rec0")
    assert not list(tmp_path.glob(".poses.zarr.*")) and not list(tmp_path.glob(".report.*"))


def test_report_refuses_to_replace_a_foreign_folder(tmp_path: Path, recording: dict) -> None:
    raw = write_raw_store(
        tmp_path / "raw.zarr", recording["rgb"], recording["depth"], recording["wheel"], recording["gt"]
    )
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("precious")
    with pytest.raises(RefineError, match="not a refine report"):
        refine(tmp_path, raw, report=str(tmp_path / "mine"))
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "precious"


@pytest.mark.slow
def test_cli_refine(tmp_path: Path, recording: dict) -> None:
    from pipeline.cli import app

    raw = write_raw_store(
        tmp_path / "raw.zarr", recording["rgb"], recording["depth"], recording["wheel"], recording["gt"]
    )
    params = tmp_path / "params.yaml"
    params.write_text("refine:\n  downscale: 2\n  icp: {block: 2}\n")
    runner = CliRunner()
    result = runner.invoke(
        app,
        [
            "refine",
            "--raw",
            str(raw),
            "--out",
            str(tmp_path / "p.zarr"),
            "--report",
            str(tmp_path / "r"),
            "--params",
            str(params),
            "--workers",
            "1",
            "--no-kiss-icp",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "refined 1 recording(s)" in result.output and "RPE6" in result.output
    open_store(tmp_path / "p.zarr", "poses")
    bad = runner.invoke(
        app,
        [
            "refine",
            "--raw",
            str(tmp_path / "missing.zarr"),
            "--out",
            str(tmp_path / "q.zarr"),
            "--params",
            str(params),
            "--workers",
            "1",
        ],
    )
    assert bad.exit_code == 2 and "no store at" in bad.output and "Traceback" not in bad.output
    wrong = runner.invoke(
        app, ["refine", "--raw", str(raw), "--method", "sift", "--params", str(params), "--workers", "1"]
    )
    # the flag typed is named (not the params key), and the advice does not ask to remove a key from the file
    assert wrong.exit_code == 2 and "--method: 'sift' is not one of" in wrong.output
    assert "remove the key" not in wrong.output


# ------------------------------------------------------------------------------------------ units


def test_gyro_integration_matches_a_constant_rate() -> None:
    t = 1_000_000_000 + np.arange(0, 201) * 5_000_000  # 1 s at 200 Hz
    w = np.tile([0.0, 0.0, 0.3], (len(t), 1))  # 0.3 rad/s yaw, in an IMU frame rotated 90 deg about x
    T_base_imu = make_pose(_rotation_deg([90.0, 0.0, 0.0]), [0, 0, 0.2])
    track = integrate_gyro(t, w @ T_base_imu[:3, :3], T_base_imu)  # samples expressed in the IMU frame
    R = track.relative(np.array([t[0]]), np.array([t[-1]]))[0]
    np.testing.assert_allclose(R, _rotation_deg([0.0, 0.0, np.degrees(0.3)]), atol=1e-9)
    cam = camera_rotation(R[None], T_BASE_CAMERA)[0]
    expected = relative_camera_motion(T_BASE_CAMERA, np.eye(4), make_pose(R, [0, 0, 0]))[:3, :3]
    np.testing.assert_allclose(cam, expected, atol=1e-12)
    assert integrate_gyro(t[:1], w[:1], None) is None


def _graph_case(n: int = 40, bias: float = 0.0008, outlier: bool = False):
    """Base poses moving 2 cm per frame along x; consecutive RGB-D estimates biased by ``bias`` m, exact gap-6
    estimates, a wheel 10 % long with a loose noise model; optionally one gap estimate 10 cm off."""
    from stages.refine.config import WheelNoise
    from stages.refine.noise import wheel_covariance

    rng = np.random.default_rng(0)
    truth = np.stack([make_pose(np.eye(3), [0.02 * k, 0.0, 0.0]) for k in range(n)])
    wheel = np.stack([make_pose(np.eye(3), [0.022 * k, 0.0, 0.0]) for k in range(n)])
    edges, measured, cov = [], [], []
    tight = np.diag([np.radians(0.05) ** 2] * 3 + [0.0005**2] * 3)
    for i in range(n - 1):
        edges.append((i, i + 1))
        measured.append(make_pose(np.eye(3), [0.02 + bias, 0.0, rng.normal(0, 0.0002)]))
        cov.append(tight)
    for i in range(0, n - 6, 2):
        edges.append((i, i + 6))
        T = make_pose(np.eye(3), [0.12 + rng.normal(0, 0.0002), 0.0, 0.0])
        if outlier and i == 10:
            T = make_pose(np.eye(3), [0.12, 0.1, 0.0])
        measured.append(T)
        cov.append(tight)
    wheel_cov = np.stack(
        [wheel_covariance(invert(wheel[k]) @ wheel[k + 1], 1 / 15, WheelNoise()) for k in range(n - 1)]
    )
    data = GraphInput(
        n,
        wheel,
        wheel_cov,
        None,
        None,
        np.array(edges, np.int32),
        np.stack(measured),
        np.stack(cov),
        np.ones(len(edges), bool),
    )
    return data, truth


def test_factor_graph_gap_factors_beat_chaining() -> None:
    from stages.refine.config import GraphConfig
    from stages.refine.factor_graph import chained_start

    data, truth = _graph_case()
    result = optimise(data, GraphConfig())
    assert result.converged, result.message
    E = np.eye(4)
    err_chain, _ = rpe(chained_start(data), truth, E, 6)
    err_graph, _ = rpe(result.poses, truth, E, 6)
    err_wheel, _ = rpe(data.wheel, truth, E, 6)
    assert np.median(err_graph) < 0.3 * np.median(err_chain) < np.median(err_wheel)
    assert (result.weights > 0.5).all()


def test_factor_graph_downweights_a_wrong_estimate() -> None:
    from stages.refine.config import GraphConfig

    data, truth = _graph_case(bias=0.0, outlier=True)
    result = optimise(data, GraphConfig())
    bad = int(np.flatnonzero((data.edges[:, 0] == 10) & (data.edges[:, 1] == 16))[0])
    assert result.weights[bad] < GraphConfig().downweighted
    assert np.delete(result.weights, bad).min() > 0.5
    err, _ = rpe(result.poses, truth, np.eye(4), 6)
    assert np.max(err) < 0.002  # the 10 cm outlier did not bend the trajectory


def test_factor_graph_that_does_not_converge_keeps_the_chain() -> None:
    from stages.refine.config import GraphConfig
    from stages.refine.factor_graph import chained_start

    data, _ = _graph_case()
    result = optimise(data, GraphConfig(max_iterations=1))
    assert not result.converged and "did not converge" in result.message
    np.testing.assert_allclose(result.poses, chained_start(data))


def test_ate_and_rpe_of_a_shifted_trajectory() -> None:
    truth = np.stack([make_pose(np.eye(3), [0.1 * k, 0, 0]) for k in range(10)])
    moved = truth.copy()
    moved[:, :3, 3] += [1.0, 2.0, 0.0]  # a rigid offset: no ATE after alignment, no RPE
    assert ate(moved, truth)["rmse"] < 1e-9
    t_err, r_err = rpe(moved, truth, T_BASE_CAMERA, 3)
    assert t_err.max() < 1e-9 and r_err.max() < 1e-6
    scaled = truth.copy()
    scaled[:, 0, 3] *= 1.1
    assert rpe(scaled, truth, np.eye(4), 1)[0] == pytest.approx(np.full(9, 0.01))


def test_params_section_maps_onto_the_config(tmp_path: Path) -> None:
    from pipeline.params import ParamsError, stage_config

    path = tmp_path / "params.yaml"
    path.write_text("refine:\n  method: colored_icp\n  graph: {gaps: [3, 6]}\n")
    config = stage_config("refine", RefineConfig, path)
    assert config.method == "colored_icp" and config.gap_list == [3, 6]
    path.write_text("refine:\n  graph: {gaps: [9]}\n")
    with pytest.raises(ParamsError, match="delta_max"):
        stage_config("refine", RefineConfig, path)
    assert issubclass(RefineError, CroptrailError)
    assert K.shape == (3, 3) and zarr is not None


# ------------------------------------------------------------------------------------------ helpers


def _rotation_deg(xyz: list[float]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", xyz, degrees=True).as_matrix()


def _splat(rgb: np.ndarray, depth: np.ndarray, K_: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward-project every pixel with depth by T into a new view; the nearest wins; unseen pixels stay empty."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    ok = depth > 0
    z = depth[ok]
    p = np.stack([(u[ok] - K_[0, 2]) / K_[0, 0] * z, (v[ok] - K_[1, 2]) / K_[1, 1] * z, z], axis=-1)
    q = p @ T[:3, :3].T + T[:3, 3]
    uq = np.rint(K_[0, 0] * q[:, 0] / q[:, 2] + K_[0, 2]).astype(int)
    vq = np.rint(K_[1, 1] * q[:, 1] / q[:, 2] + K_[1, 2]).astype(int)
    inside = (q[:, 2] > 0) & (uq >= 0) & (uq < w) & (vq >= 0) & (vq < h)
    order = np.argsort(-q[inside, 2])  # far first, so the nearest is written last
    out_d = np.zeros((h, w))
    out_c = np.zeros_like(rgb)
    ui, vi = uq[inside][order], vq[inside][order]
    out_d[vi, ui] = q[inside, 2][order]
    out_c[vi, ui] = rgb[ok][inside][order]
    return out_c, out_d


@pytest.mark.slow
def test_a_rejected_estimate_gets_a_geometric_second_try(
    tmp_path: Path, recording: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Glare throws the photometric estimate into a wrong basin (here: forced 5 cm off); ICP from the prior
    saves the pair."""
    from stages.refine.open3d_backend import Estimator
    from stages.refine.quality import FLAG_RETRY

    real_coarse, real_fine = Estimator.coarse, Estimator.fine

    def off(T: np.ndarray) -> np.ndarray:
        T = T.copy()
        T[0, 3] += 0.05
        return T

    def misled_coarse(self, source, target, init):
        T = real_coarse(self, source, target, init)
        return off(T) if source.index == 2 and target.index == 3 else T

    def misled_fine(self, source, target, init, full_resolution=True):
        out = real_fine(self, source, target, init, full_resolution)
        return [off(T) for T in out] if source.index == 2 and target.index == 3 else out

    monkeypatch.setattr(Estimator, "coarse", misled_coarse)
    monkeypatch.setattr(Estimator, "fine", misled_fine)
    raw = write_raw_store(
        tmp_path / "raw.zarr", recording["rgb"], recording["depth"], recording["wheel"], recording["gt"]
    )
    _, out = refine(tmp_path, raw, graph={"fusion": "chain"})
    k = int(np.flatnonzero((out.pairs.edges[:, 0] == 2) & (out.pairs.edges[:, 1] == 3))[0])
    assert out.pairs.status[k] == REFINED and out.pairs.flags[k] & FLAG_RETRY
    t_err, _ = camera_motion_errors(out.trajectories["refined"], recording["gt"], 1)
    assert t_err[2] <= 1e-3
    _, no_retry = refine(tmp_path, raw, graph={"fusion": "chain"}, gate={"geometric_retry": False})
    assert no_retry.pairs.status[k] in (
        FALLBACK_JUMP,
        FALLBACK_QUALITY,
    )  # worse than the prior, or beyond its noise model
