"""The simulator's bags: readable by standard tools, as configured, consistent with their own ground truth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from data_schema.geometry import interpolate_poses, invert, make_pose, project, transform_points
from pipeline.cli import app
from stages.simulate import SimulateConfig, run
from stages.simulate.config import CalibrationError, ColourNoise, OdometryNoise, SyncError
from stages.simulate.motion import GroundTruth, camera_extrinsics, intrinsics, simulate_wheel_odometry
from stages.simulate.recording import TOPICS, recording_calibration, recording_scene

TINY = {"recordings": 1, "duration": 1.0, "width": 128, "height": 96, "fps": 15.0}
#: A perfectly calibrated camera whose depth is exposed with the colour (the camera-odometry offset stays on).
EXACT_CALIBRATION = {
    "calibration": CalibrationError(
        mount_rotation_deg=0.0, mount_translation_m=0.0, focal_error=0.0, principal_point_error=0.0
    ),
    "sync": SyncError(colour_depth_offset_ms=0.0),
}


def _messages(bag: Path) -> dict[str, list[tuple[int, object]]]:
    out: dict[str, list[tuple[int, object]]] = {}
    with AnyReader([bag]) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return out


def _pose(msg: object) -> np.ndarray:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation  # type: ignore[attr-defined]  # rosbags messages are typed object
    return make_pose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), [p.x, p.y, p.z])


def _stamp(msg: object) -> int:
    s = msg.header.stamp  # type: ignore[attr-defined]  # rosbags messages are typed object
    return s.sec * 1_000_000_000 + s.nanosec


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["ros1", "mcap", "sqlite3"])
def test_bags_have_the_configured_topics_types_rates_and_counts(simulated_bag, fmt: str) -> None:
    bag = simulated_bag(fmt)
    with AnyReader([bag]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert types == {
        TOPICS["color"]: "sensor_msgs/msg/Image",
        TOPICS["depth"]: "sensor_msgs/msg/Image",
        TOPICS["camera_info"]: "sensor_msgs/msg/CameraInfo",
        TOPICS["labels"]: "sensor_msgs/msg/Image",
        TOPICS["tf_static"]: "tf2_msgs/msg/TFMessage",
        TOPICS["odom"]: "nav_msgs/msg/Odometry",
        TOPICS["imu"]: "sensor_msgs/msg/Imu",
        TOPICS["ground_truth"]: "nav_msgs/msg/Odometry",
        # the field preset's defaults: SB20's wheel in view (its mask, latched) and the nuisances' affected flags
        TOPICS["robot_mask"]: "sensor_msgs/msg/Image",
        TOPICS["affected"]: "sensor_msgs/msg/Image",
    }
    frames = int(TINY["duration"] * TINY["fps"])
    assert counts[TOPICS["color"]] == counts[TOPICS["depth"]] == counts[TOPICS["camera_info"]] == frames
    assert counts[TOPICS["labels"]] == len(range(0, frames, 10))  # conftest SIM_SIZE: label_every 10
    assert counts[TOPICS["odom"]] == counts[TOPICS["ground_truth"]] == 51  # 50 Hz over [0, 1] s
    assert counts[TOPICS["imu"]] == 200
    assert counts[TOPICS["tf_static"]] == 1
    assert counts[TOPICS["robot_mask"]] == 1 and counts[TOPICS["affected"]] == frames
    msgs = _messages(bag)
    colour = msgs[TOPICS["color"]]
    stamps = np.array([_stamp(m) for _, m in colour])
    assert np.all(np.diff(stamps) > 0)
    assert abs(np.median(np.diff(stamps)) / 1e9 - 1 / TINY["fps"]) < 2e-3
    image = colour[0][1]
    assert (image.width, image.height, image.encoding) == (128, 96, "rgb8")
    assert image.header.frame_id == "camera_color_optical_frame"
    assert msgs[TOPICS["depth"]][0][1].encoding == "16UC1"
    assert msgs[TOPICS["odom"]][0][1].header.frame_id == "odom"
    assert msgs[TOPICS["odom"]][0][1].child_frame_id == "base_link"
    chain = {(t.header.frame_id, t.child_frame_id) for t in msgs[TOPICS["tf_static"]][0][1].transforms}
    assert ("base_link", "camera_link") in chain and ("camera_link", "camera_color_optical_frame") in chain
    # receive times never run backwards: a recorder writes in arrival order
    with AnyReader([bag]) as reader:
        receive = [t for _, t, _ in reader.messages()]
    assert receive == sorted(receive)


def test_mcap_bag_reads_with_the_mcap_library(simulated_bag) -> None:
    bag = simulated_bag("mcap")
    counts: dict[str, int] = {}
    with open(next(bag.glob("*.mcap")), "rb") as f:
        reader = make_reader(f)
        for _schema, channel, _message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        summary_schemas = {s.name for s in reader.get_summary().schemas.values()}
    assert counts[TOPICS["color"]] == 15 and counts[TOPICS["imu"]] == 200
    assert "sensor_msgs/msg/Image" in summary_schemas


def test_ground_truth_in_the_bag_reproduces_its_labels_and_depth(tmp_path: Path) -> None:
    """GT is self-consistent: the bag's own GT poses, tf_static and CameraInfo re-render its label images
    exactly, plant points project onto pixels of their class, and depth matches within the noise model.

    Run with the calibration error and the colour-depth offset at 0 (with them, the bag's tf_static and
    CameraInfo are wrong on purpose: test_published_calibration_is_off_by_the_configured_amount), but
    with the default camera-odometry offset: ground truth is on the camera's clock, so it stays exact."""
    from stages.simulate.render import render

    config = SimulateConfig(
        out=str(tmp_path / "bags"), label_every=1, **EXACT_CALIBRATION, **{**TINY, "width": 160, "height": 128}
    )
    assert config.sync.camera_odom_offset_ms > 0
    summary = run(config)
    msgs = _messages(Path(summary.recordings[0].path))
    scene = recording_scene(config, 0)
    info = msgs[TOPICS["camera_info"]][0][1]
    K = np.asarray(info.K).reshape(3, 3)
    tf = {t.child_frame_id: t.transform for t in msgs[TOPICS["tf_static"]][0][1].transforms}

    def matrix(transform: object) -> np.ndarray:
        t, q = transform.translation, transform.rotation  # type: ignore[attr-defined]  # rosbags messages are typed object
        return make_pose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), [t.x, t.y, t.z])

    T_base_camera = matrix(tf["camera_link"]) @ matrix(tf["camera_color_optical_frame"])
    gt_stamps = np.array([_stamp(m) for _, m in msgs[TOPICS["ground_truth"]]])
    gt_poses = np.stack([_pose(m) for _, m in msgs[TOPICS["ground_truth"]]])
    centroids = scene.vertices[scene.triangles].mean(axis=1)
    plant = np.flatnonzero(scene.triangle_class > 0)
    mask_msg = msgs[TOPICS["robot_mask"]][0][1]  # the wheel hides the scene there: background by contract
    robot = mask_msg.data.reshape(mask_msg.height, mask_msg.width) > 0
    assert 0 < robot.mean() < 0.2
    same = total = checked = agree = depth_ok = 0
    for (_, label_msg), (_, depth_msg) in zip(msgs[TOPICS["labels"]][::3], msgs[TOPICS["depth"]][::3], strict=True):
        labels = label_msg.data.reshape(label_msg.height, label_msg.width)
        depth = depth_msg.data.view(np.uint16).reshape(depth_msg.height, depth_msg.width) / 1000.0
        T_world_base, _ = interpolate_poses(gt_stamps, gt_poses, [_stamp(label_msg)])
        T_world_camera = T_world_base[0] @ T_base_camera
        again = render(scene, T_world_camera, K, info.width, info.height)
        assert (labels[robot] == 0).all()
        same += int((again.label == labels)[~robot].sum())
        total += int((~robot).sum())
        # plant points: project, keep those whose pixel-centre ray hits the same plant (thin blades can
        # fall between pixel centres), and compare class and depth at that pixel
        uv, z = project(transform_points(invert(T_world_camera), centroids[plant]), K)
        u, v = np.round(uv[:, 0]), np.round(uv[:, 1])
        inside = np.flatnonzero((z > 0) & (u >= 0) & (u < info.width) & (v >= 0) & (v < info.height))
        uu, vv = u[inside].astype(int), v[inside].astype(int)
        hit_plant = (again.instance[vv, uu] == scene.triangle_instance[plant][inside]) & ~robot[vv, uu]
        uu, vv, zz, tri = uu[hit_plant], vv[hit_plant], z[inside][hit_plant], plant[inside][hit_plant]
        checked += len(tri)
        agree += int((labels[vv, uu] == scene.triangle_class[tri]).sum())
        # the depth sensor's reading at that pixel vs the exact range at the pixel centre (the centroid
        # itself lies up to half a pixel away, on a possibly steep leaf)
        measured, exact = depth[vv, uu], again.depth[vv, uu]
        has = measured > 0
        # 4 sigma of the noise model + half a disparity step + the millimetre rounding
        step = config.depth.disparity_step_px / config.depth.focal_baseline * exact**2
        tolerance = 4 * config.depth.sigma_at_1m * exact**2 + step / 2 + 0.001
        # away from depth edges the reading is the noise model's; on an edge (a > 3 cm jump within the
        # pixel's 3x3 neighbourhood, see DepthNoise.flying_pixels) it may be a blend of the two surfaces
        near = cv2.erode(again.depth, np.ones((3, 3), np.uint8))[vv, uu]
        far = cv2.dilate(again.depth, np.ones((3, 3), np.uint8))[vv, uu]
        edge = far - near > 0.03
        within = np.abs(measured - exact) < tolerance
        blended = (measured > near - tolerance) & (measured < far + tolerance)
        depth_ok += int(np.where(edge, blended, within)[has].sum()) + int((~has).sum())
        assert np.median(np.abs(exact - zz)) < 0.005  # the pixel shows the centroid's surface
    assert same / total > 0.999, f"re-rendered labels differ at {total - same} of {total} pixels"
    assert checked > 500
    assert agree / checked > 0.99, f"only {agree}/{checked} plant points land on their class"
    assert depth_ok / checked > 0.97, f"only {depth_ok}/{checked} depths within the noise model"


def test_published_calibration_is_off_by_the_configured_amount(tmp_path: Path) -> None:
    """tf_static and CameraInfo carry the perturbed calibration, off from the true one (which the renderer
    uses) by exactly the configured angle, distance, focal and principal-point errors; each recording
    draws its own directions, reproducibly."""
    cal = CalibrationError(
        mount_rotation_deg=1.5, mount_translation_m=0.02, focal_error=0.004, principal_point_error=0.006
    )
    config = SimulateConfig(out=str(tmp_path / "bags"), calibration=cal, **TINY)
    summary = run(config)
    msgs = _messages(Path(summary.recordings[0].path))
    truth = recording_calibration(config, 0)
    K_bag = np.asarray(msgs[TOPICS["camera_info"]][0][1].K).reshape(3, 3)
    np.testing.assert_allclose(K_bag, truth.K_published, atol=1e-12)
    K_true = intrinsics(config.width, config.height, config.horizontal_fov_deg)
    np.testing.assert_allclose(truth.K, K_true)
    assert np.allclose(K_bag[0, 0] / K_true[0, 0], K_bag[1, 1] / K_true[1, 1])
    assert abs(abs(K_bag[0, 0] / K_true[0, 0] - 1) - 0.004) < 1e-12
    assert np.hypot(*(K_bag[:2, 2] - K_true[:2, 2])) == pytest.approx(0.006 * config.width, rel=1e-9)

    tf = {t.child_frame_id: t.transform for t in msgs[TOPICS["tf_static"]][0][1].transforms}

    def matrix(transform: object) -> np.ndarray:
        t, q = transform.translation, transform.rotation  # type: ignore[attr-defined]  # rosbags messages are typed object
        return make_pose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), [t.x, t.y, t.z])

    T_bag = matrix(tf["camera_link"]) @ matrix(tf["camera_color_optical_frame"])
    T_true = camera_extrinsics("field", config.preset_value("camera_height"))["T_base_camera"]
    np.testing.assert_allclose(T_bag, truth.tf_published["T_base_camera"], atol=1e-9)
    error = invert(T_true) @ T_bag
    assert np.degrees(Rotation.from_matrix(error[:3, :3]).magnitude()) == pytest.approx(1.5, abs=1e-6)
    assert np.linalg.norm(error[:3, 3]) == pytest.approx(0.02, abs=1e-8)
    # the true values are recorded in the manifest, for evaluation
    import json

    manifest = json.loads((Path(summary.out) / "simulation.json").read_text())
    np.testing.assert_allclose(manifest["recordings"][0]["truth"]["T_base_camera"], T_true, atol=1e-12)
    # another recording draws other directions; the same one draws the same again
    other = recording_calibration(config.model_copy(update={"recordings": 2}), 1)
    assert not np.allclose(other.K_published, truth.K_published)
    np.testing.assert_array_equal(recording_calibration(config, 0).K_published, truth.K_published)
    exact = recording_calibration(SimulateConfig(**EXACT_CALIBRATION, **TINY), 0)
    np.testing.assert_allclose(exact.K_published, exact.K)
    np.testing.assert_allclose(exact.tf_published["T_base_camera"], exact.tf["T_base_camera"], atol=1e-12)


def test_camera_stamps_lag_odometry_by_the_offset_and_ground_truth_follows_the_camera(tmp_path: Path) -> None:
    """The camera's clock runs ``camera_odom_offset_ms`` late against odometry and IMU; ground truth is
    published on the camera's clock, so GT interpolated at a colour stamp is the base's pose at that
    frame's true time (the GT test above re-renders labels through it)."""
    offset_ms = 40.0
    config = SimulateConfig(
        out=str(tmp_path / "bags"), sync=SyncError(camera_odom_offset_ms=offset_ms), stamp_jitter_ms=0.0, **TINY
    )
    msgs = _messages(Path(run(config).recordings[0].path))
    odom = np.array([_stamp(m) for _, m in msgs[TOPICS["odom"]]])
    truth = np.array([_stamp(m) for _, m in msgs[TOPICS["ground_truth"]]])
    colour = np.array([_stamp(m) for _, m in msgs[TOPICS["color"]]])
    np.testing.assert_array_equal(truth - odom, int(offset_ms * 1e6))
    nominal = odom[0] + np.round(np.arange(len(colour)) / config.fps * 1e9).astype(np.int64)
    np.testing.assert_allclose(colour - nominal, offset_ms * 1e6, atol=2)
    for topic in ("camera_info", "labels"):  # the whole camera driver runs on the late clock
        assert np.isin([_stamp(m) for _, m in msgs[TOPICS[topic]]], colour).all(), topic
    depth = np.array([_stamp(m) for _, m in msgs[TOPICS["depth"]]])
    assert ((depth - colour >= 0) & (depth - colour < 1_000_000)).all()
    # odometry and IMU stay on the robot's clock
    imu = np.array([_stamp(m) for _, m in msgs[TOPICS["imu"]]])
    assert imu[0] == odom[0]


def _glare_run(tmp_path: Path, name: str, glare: float, seed: int = 0) -> tuple[dict, dict]:
    config = SimulateConfig(
        out=str(tmp_path / name),
        seed=seed,
        label_every=5,
        colour=ColourNoise(labelled_glare=glare, glare_probability=0.0),
        **TINY,
    )
    summary = run(config)
    return _messages(Path(summary.recordings[0].path)), {"glare_frames": summary.recordings[0].glare_frames}


@pytest.mark.slow
def test_labelled_glare_saturates_only_labelled_frames_and_keeps_their_labels(tmp_path: Path) -> None:
    """Mechanism check: patches exactly R == G == B == 255 on labelled frames only, covering the
    configured fraction, over plants too; labels, depth and every other frame as without glare."""
    clean, clean_info = _glare_run(tmp_path, "clean", 0.0)
    glare, glare_info = _glare_run(tmp_path, "glare", 1.0)
    assert clean_info["glare_frames"] == 0 and glare_info["glare_frames"] == 3
    labelled = {_stamp(m) for _, m in glare[TOPICS["labels"]]}
    assert len(labelled) == 3
    for topic in ("labels", "depth", "camera_info", "odom", "ground_truth"):
        assert [bytes(m.data) if hasattr(m, "data") else _stamp(m) for _, m in glare[TOPICS[topic]]] == [
            bytes(m.data) if hasattr(m, "data") else _stamp(m) for _, m in clean[TOPICS[topic]]
        ], topic
    cfg = ColourNoise()
    labels = {_stamp(m): m.data.reshape(m.height, m.width) for _, m in glare[TOPICS["labels"]]}
    for (_, a), (_, b) in zip(clean[TOPICS["color"]], glare[TOPICS["color"]], strict=True):
        before = a.data.reshape(a.height, a.width, 3)
        after = b.data.reshape(b.height, b.width, 3)
        if _stamp(b) not in labelled:
            assert np.array_equal(before, after)  # never on unlabelled frames
            continue
        saturated = (after == 255).all(axis=-1)
        natural = (before == 255).all(axis=-1)
        fraction = (saturated & ~natural).mean()
        assert cfg.labelled_glare_min_coverage - 0.01 <= fraction <= cfg.labelled_glare_max_coverage + 0.01
        assert (after.astype(int) >= before.astype(int)).all()  # patch and bloom only ever brighten
        plant = labels[_stamp(b)] > 0
        assert (saturated & plant).any() and (saturated & ~plant).any()  # over plants and soil alike
    again, _ = _glare_run(tmp_path, "again", 1.0)
    other, _ = _glare_run(tmp_path, "other", 1.0, seed=1)
    colours = lambda msgs: [bytes(m.data) for _, m in msgs[TOPICS["color"]]]  # noqa: E731  # a one-line local reader reads best as a lambda
    assert colours(again) == colours(glare) and colours(other) != colours(glare)


def test_labelled_glare_is_off_by_default() -> None:
    assert SimulateConfig().colour.labelled_glare == 0.0


@pytest.mark.parametrize(
    ("section", "values", "message"),
    [
        ("sync", {"camera_odom_offset_ms": -5.0}, "greater than or equal to 0"),
        ("sync", {"camera_odom_offset_ms": 500.0}, "less than or equal to 200"),
        ("sync", {"colour_depth_offset_ms": -150.0}, "greater than or equal to -100"),
        ("calibration", {"mount_rotation_deg": -1.0}, "greater than or equal to 0"),
        ("calibration", {"mount_translation_m": -0.01}, "greater than or equal to 0"),
        ("calibration", {"focal_error": -0.005}, "greater than or equal to 0"),
        ("calibration", {"principal_point_error": 0.7}, "less than 0.5"),
        ("depth", {"correlated_share": 1.2}, "less than or equal to 1"),
        ("depth", {"correlation_px": 0.0}, "greater than 0"),
        ("depth", {"disparity_step_px": -0.0625}, "greater than or equal to 0"),
        ("depth", {"flying_pixels": 1.5}, "less than or equal to 1"),
        ("depth", {"baseline_m": 0.0}, "greater than 0"),
        ("depth", {"stereo_focal_px": -430.0}, "greater than 0"),
        ("colour", {"labelled_glare": 1.1}, "less than or equal to 1"),
        ("colour", {"labelled_glare": -0.1}, "greater than or equal to 0"),
        ("colour", {"labelled_glare_max_coverage": 1.0}, "less than 1"),
        ("colour", {"labelled_glare_min_coverage": 0.4, "labelled_glare_max_coverage": 0.2}, "must not exceed"),
    ],
)
def test_bad_nuisance_parameters_are_refused_at_load(section: str, values: dict, message: str) -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=message) as info:
        SimulateConfig.model_validate({section: values})
    assert section in str(info.value) or "labelled_glare" in str(info.value)


def test_wheel_odometry_drift_matches_the_configured_scale_error_and_slip() -> None:
    rng = np.random.default_rng(3)
    gt = GroundTruth.draw("field", 0.4, rng)
    distance_gt = 0.4 * 20.0
    base = SimulateConfig(odometry=OdometryNoise(scale_error=0.03, slip_rate=0.0, slip_magnitude=0.0, speed_noise=0.0))
    clean = simulate_wheel_odometry(gt, base, 20.0, np.random.default_rng(1))
    ratio = np.linalg.norm(np.diff(clean.pose[:, :3, 3], axis=0), axis=1).sum() / distance_gt
    assert abs(abs(ratio - 1.0) - 0.03) < 0.002  # the scale error, nothing else
    assert not clean.slipping.any()
    slippy = SimulateConfig(odometry=OdometryNoise(scale_error=0.0, slip_rate=1.0, slip_magnitude=0.3, speed_noise=0.0))
    slipped = simulate_wheel_odometry(gt, slippy, 20.0, np.random.default_rng(1))
    travelled = np.linalg.norm(np.diff(slipped.pose[:, :3, 3], axis=0), axis=1).sum()
    fraction = slipped.slipping.mean()
    assert 0.2 < fraction < 0.7  # ~1 event/s of ~0.6 s
    # wheels spin faster than the ground moves during slip: distance is over-estimated accordingly
    assert 1.02 < travelled / distance_gt < 1.0 + 0.3 * 1.5 * fraction + 0.01


@pytest.mark.slow
def test_same_seed_same_bags_and_other_seed_differs(tmp_path: Path) -> None:
    def payloads(seed: int, name: str) -> list[bytes]:
        summary = run(SimulateConfig(out=str(tmp_path / name), seed=seed, **TINY))
        with AnyReader([Path(summary.recordings[0].path)]) as reader:
            return [bytes(raw) for _, _, raw in reader.messages()]

    first, again, other = payloads(7, "a"), payloads(7, "b"), payloads(8, "c")
    assert first == again
    assert first != other and len(first) == len(other)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--speed", "-0.4"], "speed must be positive"),
        (["--preset", "orchard"], "preset"),
        (["--fps", "0"], "fps must be in"),
        (["--width", "100"], "width 100 is not supported"),
    ],
)
def test_bad_parameters_give_clear_errors_and_write_nothing(tmp_path: Path, flags: list[str], message: str) -> None:
    out = tmp_path / "bags"
    result = CliRunner().invoke(app, ["simulate", "--out", str(out), "--duration", "1", *flags])
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert "Traceback" not in result.output
    assert not out.exists() and not list(tmp_path.iterdir())


def test_refuses_to_overwrite_a_folder_that_is_not_a_simulation(tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    result = CliRunner().invoke(
        app, ["simulate", "--out", str(out), "--duration", "0.5", "--width", "64", "--height", "64"]
    )
    assert result.exit_code == 2
    assert "not an earlier croptrail simulation" in result.output
    assert (out / "thesis.tex").read_text() == "precious"


@pytest.mark.slow
def test_cli_writes_bags_manifest_and_a_preview(tmp_path: Path) -> None:
    out, preview = tmp_path / "bags", tmp_path / "preview.png"
    result = CliRunner().invoke(
        app,
        [
            "simulate",
            "--preset",
            "glasshouse",
            "--out",
            str(out),
            "--duration",
            "0.7",
            "--width",
            "96",
            "--height",
            "64",
            "--recordings",
            "2",
            "--workers",
            "1",
            "--format",
            "mcap",
            "--preview",
            str(preview),
        ],
    )
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["glasshouse_0000_000", "glasshouse_0000_001", "simulation.json"]
    assert preview.stat().st_size > 10_000
    assert "glasshouse_0000_001" in result.output


@pytest.mark.slow
def test_the_sunny_variant_changes_the_colour_images_only(tmp_path: Path) -> None:
    """colour.cast_shadows 1 darkens shaded soil (more dark pixels), and leaves depth, labels and odometry as they
    were: the nuisance is a lighting change, drawn from no stream the rest of the recording uses."""
    runs = {}
    for strength in (0.0, 1.0):
        config = SimulateConfig.model_validate(
            {"out": str(tmp_path / f"bags{strength}"), **TINY, "duration": 0.4, "colour": {"cast_shadows": strength}}
        )
        runs[strength] = _messages(Path(run(config).recordings[0].path))
    plain, sunny = runs[0.0], runs[1.0]
    for topic in (TOPICS["depth"], TOPICS["labels"], TOPICS["odom"]):
        assert [m for _, m in plain[topic]].__repr__() == [m for _, m in sunny[topic]].__repr__(), topic

    def dark_share(msgs: dict) -> float:
        images = [np.asarray(m.data).reshape(m.height, m.width, 3) for _, m in msgs[TOPICS["color"]]]
        return float(np.mean([(img.mean(axis=2) < 40).mean() for img in images]))

    assert dark_share(sunny) > dark_share(plain) + 0.02
