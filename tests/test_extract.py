"""``croptrail extract`` end to end: simulated bags of every format, real recordings, and the CLI.

Every expected value is read straight from the bag with rosbags (or from the simulator's own
geometry), never from the code under test, so a wrong pixel, stamp, pose or calibration fails.
Bad inputs are in ``test_extract_bad_inputs.py``.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
import zarr
from conftest import SIM_SIZE, no_store_left
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from data_schema import open_store
from data_schema.geometry import compose, interpolate_poses, make_pose
from pipeline.cli import app
from stages.extract import ExtractConfig, ExtractError, list_topics
from stages.extract import run as extract
from stages.extract.bagio import open_bag
from stages.extract.index import index_bag
from stages.simulate.bagwriter import BagWriter, RosMessages
from stages.simulate.config import PRESET_DEFAULTS, SimulateConfig
from stages.simulate.motion import camera_extrinsics, intrinsics
from stages.simulate.recording import TOPICS, recording_calibration

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
needs_real = pytest.mark.skipif(
    not REAL.is_dir(), reason=f"the real recordings folder {REAL} is absent (it lives beside the project, not in it)"
)
FORMATS = ("ros1", "mcap", "sqlite3")
TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)


# ------------------------------------------------------------------------------------------- helpers


def read_bag(path: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(receive_ns, message)] in bag order, deserialised by rosbags alone."""
    topics: dict[str, list[tuple[int, object]]] = {}
    with AnyReader([path], default_typestore=TYPESTORE) as reader:
        for conn, receive_ns, raw in reader.messages():
            topics.setdefault(conn.topic, []).append((receive_ns, reader.deserialize(raw, conn.msgtype)))
    return topics


def stamp(msg: object) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def pixels(msg) -> np.ndarray:
    """An uncompressed sensor_msgs/Image as the simulator wrote it (no row padding, little-endian)."""
    dtype = {"rgb8": np.uint8, "mono8": np.uint8, "16UC1": np.dtype("<u2")}[msg.encoding]
    channels = 3 if msg.encoding == "rgb8" else 1
    data = np.frombuffer(np.asarray(msg.data, dtype=np.uint8).tobytes(), dtype=dtype)
    shape = (msg.height, msg.width, channels) if channels > 1 else (msg.height, msg.width)
    return data.reshape(shape)


def pose_of(pose) -> np.ndarray:
    q, p = pose.orientation, pose.position
    return make_pose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), [p.x, p.y, p.z])


def odometry(messages) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    stamps = np.array([stamp(m) for _, m in messages], dtype=np.int64)
    poses = np.stack([pose_of(m.pose.pose) for _, m in messages])
    twist = np.array(
        [
            [
                m.twist.twist.linear.x,
                m.twist.twist.linear.y,
                m.twist.twist.linear.z,
                m.twist.twist.angular.x,
                m.twist.twist.angular.y,
                m.twist.twist.angular.z,
            ]
            for _, m in messages
        ]
    )
    return stamps, poses, twist


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def the_group(path: Path) -> zarr.Group:
    store = open_store(path, "raw")  # validates the data contract too
    assert len(store.groups) == 1
    return next(iter(store.groups.values()))


# ------------------------------------------------------------------------- simulated bags, all formats


@pytest.mark.slow
@pytest.mark.parametrize("fmt", FORMATS)
def test_simulated_bag_extracts_exactly(fmt, simulated_bag, extracted_sim):
    bag = simulated_bag(fmt)
    out, summaries = extracted_sim(fmt)
    msgs = read_bag(bag)
    colour, depth, labels = msgs[TOPICS["color"]], msgs[TOPICS["depth"]], msgs[TOPICS["labels"]]
    n = len(colour)
    assert n == 15 and len(depth) == n

    (summary,) = summaries
    assert summary.name == bag.name.removesuffix(".bag")
    assert (summary.frames, summary.colour_messages, summary.dropped) == (n, n, {})
    assert summary.labelled == len(labels) == 2
    assert summary.imu_samples == len(msgs[TOPICS["imu"]]) == 200
    assert summary.has_ground_truth and summary.odometry_coverage == 1.0
    assert summary.colour_rate_hz == pytest.approx(15.0, rel=0.02)

    g = the_group(out)
    assert g.path.rsplit("/", 1)[-1] == summary.name
    stamps = np.array([stamp(m) for _, m in colour], dtype=np.int64)
    np.testing.assert_array_equal(g["stamp_ns"][:], stamps)
    np.testing.assert_array_equal(g["rgb"][:], np.stack([pixels(m) for _, m in colour]))
    np.testing.assert_array_equal(g["depth"][:], np.stack([pixels(m) for _, m in depth]))
    assert g["rgb"].shape == (n, SIM_SIZE["height"], SIM_SIZE["width"], 3)

    # labels: exactly the annotated frames carry them, every other pixel is 255 = not annotated
    label_at = {stamp(m): pixels(m) for _, m in labels}
    labeled = np.array([s in label_at for s in stamps])
    assert labeled.sum() == 2 and labeled[0] and labeled[10]
    np.testing.assert_array_equal(g["labeled"][:], labeled)
    stored = g["label"][:]
    robot = g["robot_mask"][:].astype(bool)  # the field preset's wheel: not annotated, as robot_mask.png says
    assert robot.any() and not robot.all()
    for k, s in enumerate(stamps):
        if labeled[k]:
            np.testing.assert_array_equal(stored[k], np.where(robot, 255, label_at[s]))
            assert stored[k][~robot].max() < 255
        else:
            assert (stored[k] == 255).all()

    # calibration: CameraInfo, the simulator's own intrinsics and tf_static extrinsics
    info = msgs[TOPICS["camera_info"]][0][1]
    K = np.asarray(g.attrs["K"])
    np.testing.assert_array_equal(K, np.asarray(info.k if fmt != "ros1" else info.K).reshape(3, 3))
    # the simulator publishes a calibration that is off the true one (simulate.calibration): extract must
    # return exactly what was published
    published = recording_calibration(SimulateConfig(format=fmt, **SIM_SIZE), 0)
    np.testing.assert_allclose(K, published.K_published, atol=1e-12)
    assert not np.allclose(K, intrinsics(SIM_SIZE["width"], SIM_SIZE["height"], SimulateConfig().horizontal_fov_deg))
    assert g.attrs["image_size"] == [SIM_SIZE["width"], SIM_SIZE["height"]]
    expected_T = camera_extrinsics("field", PRESET_DEFAULTS["field"]["camera_height"])
    np.testing.assert_allclose(np.asarray(g.attrs["T_base_camera"]), published.tf_published["T_base_camera"], atol=1e-9)
    np.testing.assert_allclose(np.asarray(g.attrs["T_base_imu"]), expected_T["T_base_imu"], atol=1e-9)
    assert g.attrs["frame_ids"] == {
        "odom": "odom",
        "base": "base_link",
        "camera": "camera_color_optical_frame",
        "imu": "imu_link",
    }
    assert g.attrs["class_names"] == ["background", "crop", "weed"]  # from the simulator's manifest
    assert g.attrs["depth_units"] == "mm"
    assert g.attrs["topics"] == {
        r: TOPICS[r]
        for r in (
            "color",
            "depth",
            "labels",
            "camera_info",
            "odom",
            "ground_truth",
            "imu",
            "tf_static",
            "robot_mask",  # the field preset's wheel in view
            "affected",  # the nuisance flags published with it and the cast shadows
        )
    }

    # native-rate odometry untouched, and SE(3)-interpolated at every camera stamp
    odom_t, odom_T, odom_twist = odometry(msgs[TOPICS["odom"]])
    np.testing.assert_array_equal(g["wheel/stamp_ns"][:], odom_t)
    np.testing.assert_allclose(g["wheel/pose"][:], odom_T, atol=1e-9)
    np.testing.assert_allclose(g["wheel/twist"][:], odom_twist, atol=1e-9)
    expected_wheel, inside = interpolate_poses(odom_t, odom_T, stamps)
    assert inside.all()
    np.testing.assert_allclose(g["wheel_pose"][:], expected_wheel, atol=1e-9)
    assert not np.allclose(g["wheel_pose"][0], g["wheel_pose"][-1])  # the robot moved
    gt_t, gt_T, _ = odometry(msgs[TOPICS["ground_truth"]])
    np.testing.assert_allclose(g["gt_pose"][:], interpolate_poses(gt_t, gt_T, stamps)[0], atol=1e-9)

    # IMU at its native rate
    imu = msgs[TOPICS["imu"]]
    np.testing.assert_array_equal(g["imu/stamp_ns"][:], [stamp(m) for _, m in imu])
    np.testing.assert_allclose(
        g["imu/angular_velocity"][:],
        [[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for _, m in imu],
        atol=0,
    )
    np.testing.assert_allclose(
        g["imu/linear_acceleration"][:],
        [[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for _, m in imu],
        atol=0,
    )

    result = CliRunner().invoke(app, ["info", str(out)])
    assert result.exit_code == 0, result.output
    assert "raw" in result.stdout and summary.name in result.stdout


def test_provenance_and_layout(simulated_bag, extracted_sim):
    out, _ = extracted_sim("ros1")
    store = open_store(out, "raw")
    meta = store.provenance
    assert meta["recordings"] == ["field_0000_000"]
    assert meta["inputs"] == [
        {"path": str(simulated_bag("ros1").resolve()), "size_bytes": simulated_bag("ros1").stat().st_size}
    ]
    assert meta["config"]["inputs"] == [str(simulated_bag("ros1"))]
    g = the_group(out)
    assert g["rgb"].chunks == (1, SIM_SIZE["height"], SIM_SIZE["width"], 3)  # one frame per chunk, sharded
    assert g["rgb"].shards[0] == 15
    assert g["depth"].attrs["units"] == "mm"


def test_all_three_formats_give_the_same_data(extracted_sim):
    """The same simulated recording written as ROS1, MCAP and sqlite3 extracts to identical arrays."""
    groups = {fmt: the_group(extracted_sim(fmt)[0]) for fmt in FORMATS}
    for name in ("stamp_ns", "rgb", "depth", "label", "labeled", "wheel_pose", "wheel/pose", "imu/stamp_ns"):
        for fmt in ("mcap", "sqlite3"):
            np.testing.assert_array_equal(groups[fmt][name][:], groups["ros1"][name][:], err_msg=f"{name} of {fmt}")


@pytest.mark.slow
def test_jpeg_variant_within_codec_tolerance(extracted_sim):
    raw_out, _ = extracted_sim("ros1")
    jpeg_out, (summary,) = extracted_sim("ros1", jpeg=True)
    raw, jpeg = the_group(raw_out), the_group(jpeg_out)
    assert jpeg.attrs["topics"]["color"] == TOPICS["color_compressed"]
    assert summary.frames == 15
    np.testing.assert_array_equal(jpeg["stamp_ns"][:], raw["stamp_ns"][:])
    np.testing.assert_array_equal(jpeg["depth"][:], raw["depth"][:])
    np.testing.assert_array_equal(jpeg["label"][:], raw["label"][:])
    a, b = jpeg["rgb"][:], raw["rgb"][:]
    assert not np.array_equal(a, b)  # it really went through the codec
    quality = SimulateConfig().colour.jpeg_quality
    for k in range(len(a)):
        # The simulator's per-pixel colour noise at 128x96 costs 4:2:0 JPEG ~28.6 dB on RGB but ~36.6 dB on
        # luma; what extract must do is decode exactly what the codec gives back for the raw frame.
        ok, payload = cv2.imencode(".jpg", cv2.cvtColor(b[k], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        np.testing.assert_array_equal(a[k], cv2.cvtColor(cv2.imdecode(payload, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
        luma = psnr(cv2.cvtColor(a[k], cv2.COLOR_RGB2GRAY), cv2.cvtColor(b[k], cv2.COLOR_RGB2GRAY))
        assert luma > 30 and psnr(a[k], b[k]) > 25, f"frame {k}: PSNR {psnr(a[k], b[k]):.1f} dB, luma {luma:.1f} dB"
    # channel order: a BGR/RGB swap would keep PSNR high on grey soil but shift the channel means
    np.testing.assert_allclose(a.reshape(-1, 3).mean(0), b.reshape(-1, 3).mean(0), atol=1.5)


@pytest.mark.slow
def test_several_bags_become_several_recordings(simulated_bag, tmp_path):
    """One raw.zarr group per bag, named after it, in one store, whatever mixture of formats is given."""
    out = tmp_path / "raw.zarr"
    second = tmp_path / "in" / "second"
    shutil.copytree(simulated_bag("sqlite3"), second)
    summaries = extract(ExtractConfig(inputs=[str(simulated_bag("ros1")), str(second)], out=str(out)))
    assert [s.name for s in summaries] == ["field_0000_000", "second"]
    store = open_store(out, "raw")
    assert sorted(store.groups) == ["field_0000_000", "second"]
    assert store.provenance["recordings"] == ["field_0000_000", "second"]
    np.testing.assert_array_equal(store.group("second")["rgb"][:], store.group("field_0000_000")["rgb"][:])
    assert store.group("second").attrs["class_names"] == ["background", "crop", "weed"]


# ------------------------------------------------------------------------------------ real recordings


@pytest.mark.slow
@needs_real
def test_husky_bag_is_refused_by_the_stage_but_its_streams_read(tmp_path):
    bag = REAL / "robot_localization" / "test1.bag"
    out = tmp_path / "raw.zarr"
    with pytest.raises(ExtractError) as err:
        extract(ExtractConfig(inputs=[str(bag)], out=str(out)))
    message = str(err.value)
    assert str(bag) in message and "no color image topic" in message
    assert "/husky_velocity_controller/odom" in message  # it lists what the bag has
    no_store_left(out)

    with open_bag(bag) as reader:  # the bz2 note comes back as a value (below), not as a Python warning
        index = index_bag(reader, bag, ExtractConfig(), require_rgbd=False)
    assert index.roles["odom"] == "/husky_velocity_controller/odom" and index.roles["imu"] == "/imu/data"
    assert "color" not in index.roles
    assert index.odom_stamps.shape == (3952,) and index.odom_poses.shape == (3952, 4, 4)
    assert np.all(np.diff(index.odom_stamps) > 0)
    assert index.odom_frame == "odom"
    duration = (index.odom_stamps[-1] - index.odom_stamps[0]) / 1e9
    assert 380 < duration < 400  # 395 s recording
    assert np.isfinite(index.odom_poses).all()
    np.testing.assert_allclose(index.odom_poses[:, 3], np.tile([0, 0, 0, 1.0], (3952, 1)))
    assert np.linalg.norm(index.odom_poses[-1, :2, 3] - index.odom_poses[0, :2, 3]) > 1.0  # the robot drove
    imu = index.imu
    assert imu is not None and imu.stamp_ns.shape == (11865,)
    assert imu.angular_velocity.shape == imu.linear_acceleration.shape == (11865, 3)
    assert np.all(np.diff(imu.stamp_ns) >= 0)
    assert np.linalg.norm(imu.linear_acceleration.mean(axis=0)) == pytest.approx(9.8, abs=0.15)
    assert any("bz2-compressed" in note for note in index.warnings)


class _HideTopics:
    """A reader that does not show some topics (to read /tf odometry from a bag that also has /odom)."""

    def __init__(self, reader, hidden: set[str]):
        self._reader, self._hidden = reader, hidden

    @property
    def connections(self):
        return [c for c in self._reader.connections if c.topic not in self._hidden]

    def __getattr__(self, name: str):
        return getattr(self._reader, name)


def read_tf(bag: Path, parent: str, child: str) -> tuple[np.ndarray, np.ndarray]:
    stamps, poses = [], []
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        for conn, _, raw in reader.messages(connections=[c for c in reader.connections if c.topic == "/tf"]):
            for t in reader.deserialize(raw, conn.msgtype).transforms:
                if (t.header.frame_id, t.child_frame_id) == (parent, child):
                    q, p = t.transform.rotation, t.transform.translation
                    stamps.append(stamp(t))
                    poses.append(make_pose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), [p.x, p.y, p.z]))
    return np.array(stamps, dtype=np.int64), np.stack(poses)


@needs_real
def test_ros2_sqlite3_bag_odometry_from_tf():
    bag = REAL / "ros2" / "tf_example"
    config = ExtractConfig(base_frame="base_footprint")  # the bag's /tf is odom -> base_footprint
    roles = {t.topic: t.role for t in list_topics(str(bag), config)}
    assert roles == {"/tf": "tf", "/tf_static": "tf_static"}
    with open_bag(bag) as reader:
        assert reader.is2  # a ROS2 bag
        index = index_bag(reader, bag, config, require_rgbd=False)
    stamps, poses = read_tf(bag, "odom", "base_footprint")
    assert len(stamps) == 517
    order = np.argsort(stamps, kind="stable")
    np.testing.assert_array_equal(index.odom_stamps, stamps[order])
    np.testing.assert_allclose(index.odom_poses, poses[order], atol=1e-12)
    assert index.odom_frame == "odom" and index.odom_twist is None
    assert np.all(np.diff(index.odom_stamps) > 0)
    assert index.static_tf.frames == {"base_footprint", "base_link"}
    assert index.static_tf.lookup("base_footprint", "base_link") is not None
    assert index.imu is None and any("no IMU topic" in n for n in index.warnings)

    # with the default base frame (base_link) /tf has no odometry for it: the stream reader says nothing
    with open_bag(bag) as reader:
        plain = index_bag(reader, bag, ExtractConfig(), require_rgbd=False)
    assert plain.odom_stamps.shape == (0,)


@pytest.mark.slow
@needs_real
def test_ros2_mcap_bag_odometry_and_static_tree():
    bag = REAL / "ros2" / "nav2_turtlebot.mcap"
    topics = {t.topic: t for t in list_topics(str(bag), ExtractConfig())}
    assert {k: t.role for k, t in topics.items()} == {
        "/odom": "odom",
        "/tf": "tf",
        "/tf_static": "tf_static",
        "/amcl_pose": None,
    }
    assert topics["/odom"].count == 2639 and topics["/odom"].msgtype == "nav_msgs/msg/Odometry"
    assert topics["/odom"].rate_hz == pytest.approx(27.1, abs=0.5)

    # /tf carries odom -> base_link here (base_footprint hangs below base_link in /tf_static)
    tf_stamps, tf_poses = read_tf(bag, "odom", "base_link")
    assert len(tf_stamps) == 2639
    config = ExtractConfig(base_frame="base_link")
    with open_bag(bag) as reader:
        from_tf = index_bag(_HideTopics(reader, {"/odom"}), bag, config, require_rgbd=False)
    assert "odom" not in from_tf.roles
    np.testing.assert_array_equal(from_tf.odom_stamps, np.sort(tf_stamps))
    np.testing.assert_allclose(from_tf.odom_poses, tf_poses[np.argsort(tf_stamps, kind="stable")], atol=1e-12)
    assert from_tf.odom_frame == "odom"

    with open_bag(bag) as reader:
        from_odom = index_bag(reader, bag, config, require_rgbd=False)
    odom = read_bag(bag)["/odom"]
    odom_t, odom_T, _ = odometry(odom)
    np.testing.assert_array_equal(from_odom.odom_stamps, odom_t)
    np.testing.assert_allclose(from_odom.odom_poses, odom_T, atol=1e-12)
    # the /odom topic and the /tf odometry are the same trajectory
    np.testing.assert_allclose(from_odom.odom_poses[:, :3, 3], from_tf.odom_poses[:, :3, 3], atol=1e-6)

    tree = from_odom.static_tf
    assert ("base_link", "base_footprint") in tree.edges and len(tree.edges) == 29
    T = tree.lookup("base_link", "oakd_rgb_camera_optical_frame")
    assert T is not None
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    # an optical frame looks along the camera's z: for a forward-looking camera that is base x
    assert T[:3, 2] @ np.array([1.0, 0, 0]) > 0.9
    inverse = tree.lookup("oakd_rgb_camera_optical_frame", "base_link")
    np.testing.assert_allclose(T @ inverse, np.eye(4), atol=1e-12)


def write_rgbd_bag(
    path: Path, frames: list[tuple[np.ndarray, np.ndarray]], K: np.ndarray, T_base_link_camera: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """A ROS1 bag of real frames: rgb8 colour, 16UC1 depth, CameraInfo, tf_static, /odom at 50 Hz.

    Returns the colour stamps and T_base_camera (base_link -> camera_link -> optical) that was written.
    """
    m = RosMessages("ros1")
    t0 = 1_600_000_000 * 1_000_000_000
    period = 1_000_000_000 // 15
    stamps = t0 + period * (1 + np.arange(len(frames), dtype=np.int64))
    link_to_optical = make_pose(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), [0.0, 0.015, 0.0])
    height, width = frames[0][1].shape
    with BagWriter(path, "ros1", m) as bag:
        bag.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
        bag.add_topic("/odom", "nav_msgs/msg/Odometry")
        bag.add_topic("/camera/color/image_raw", "sensor_msgs/msg/Image")
        bag.add_topic("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo")
        bag.add_topic("/camera/depth/image_raw", "sensor_msgs/msg/Image")
        bag.write(
            "/tf_static",
            t0,
            m.tf_message(
                [
                    m.transform_stamped(t0, "base_link", "camera_link", T_base_link_camera),
                    m.transform_stamped(t0, "camera_link", "camera_optical", link_to_optical),
                ]
            ),
        )
        odom_t = np.arange(t0, stamps[-1] + 2 * period, 20_000_000)
        events = [(int(t), 0, k) for k, t in enumerate(odom_t)] + [(int(t), 1, k) for k, t in enumerate(stamps)]
        for t, kind, k in sorted(events):
            if kind == 0:
                x = 0.2 * (t - t0) / 1e9
                T = make_pose(Rotation.from_euler("z", 0.1 * x).as_matrix(), [x, 0.0, 0.0])
                bag.write("/odom", t, m.odometry(t, "odom", "base_link", T, np.zeros(6), np.eye(6), np.eye(6)))
            else:
                rgb, depth = frames[k]
                bag.write("/camera/color/camera_info", t, m.camera_info(t, "camera_optical", K, width, height))
                bag.write("/camera/color/image_raw", t, m.image(t, "camera_optical", rgb, "rgb8"))
                bag.write("/camera/depth/image_raw", t, m.image(t + 500_000, "camera_optical", depth, "16UC1"))
    return stamps, compose(T_base_link_camera, link_to_optical)


@needs_real
@pytest.mark.parametrize("source", ["rtabmap", "tum"])
def test_real_rgbd_frames_written_into_a_bag_extract_exactly(source, tmp_path):
    if source == "rtabmap":
        folder = REAL / "rtabmap_rgbd"
        names = ["17", "154", "17", "154"]
        rgb = {
            n: cv2.cvtColor(cv2.imread(str(folder / "rgb" / f"{n}.jpg"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            for n in set(names)
        }
        depth = {n: cv2.imread(str(folder / "depth" / f"{n}.png"), cv2.IMREAD_UNCHANGED) for n in set(names)}
        K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
        calib = yaml.safe_load((folder / "calib" / "17.yaml").read_text().split("\n", 1)[1])  # after "%YAML:1.0"
        np.testing.assert_allclose(np.reshape(calib["camera_matrix"]["data"], (3, 3)), K)
        local = np.vstack([np.reshape(calib["local_transform"]["data"], (3, 4)), [0, 0, 0, 1]])
        # stored in float32: make the rotation exactly orthonormal so that tf's quaternions carry it exactly
        local = make_pose(Rotation.from_matrix(local[:3, :3]).as_matrix(), local[:3, 3])
        # local_transform is base_link -> optical frame; write its camera_link part so the chain gives it back
        link_to_optical = make_pose(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), [0.0, 0.015, 0.0])
        T_link = local @ np.linalg.inv(link_to_optical)
        config = ExtractConfig(inputs=[str(tmp_path / "rtabmap.bag")], out=str(tmp_path / "raw.zarr"))
        expected_depth = {n: d for n, d in depth.items()}
    else:
        folder = REAL / "tum_single_frame"
        names = ["tum"] * 4
        rgb = {"tum": cv2.cvtColor(cv2.imread(str(folder / "TUM_color.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)}
        depth = {"tum": cv2.imread(str(folder / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)}
        K = np.array([[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])
        T_link = make_pose(Rotation.from_euler("y", 30, degrees=True).as_matrix(), [0.2, 0.0, 0.8])
        config = ExtractConfig(inputs=[str(tmp_path / "tum.bag")], out=str(tmp_path / "raw.zarr"), depth_scale=5000)
        expected_depth = {"tum": np.rint(depth["tum"].astype(np.float64) * 1000 / 5000).astype(np.uint16)}
        assert depth["tum"].max() > 40000 and expected_depth["tum"].max() < 10000  # 5000/m: 46655 -> 9.3 m
    for n in rgb:
        assert rgb[n].shape == (480, 640, 3) and depth[n].dtype == np.uint16 and depth[n].shape == (480, 640)

    stamps, T_base_camera = write_rgbd_bag(Path(config.inputs[0]), [(rgb[n], depth[n]) for n in names], K, T_link)
    (summary,) = extract(config)
    assert summary.frames == len(names) and summary.dropped == {}
    assert summary.imu_samples == 0 and not summary.has_ground_truth
    assert any("no IMU topic" in w for w in summary.warnings)
    g = the_group(Path(config.out))
    np.testing.assert_array_equal(g["stamp_ns"][:], stamps)
    np.testing.assert_array_equal(g["rgb"][:], np.stack([rgb[n] for n in names]))
    np.testing.assert_array_equal(g["depth"][:], np.stack([expected_depth[n] for n in names]))
    assert not g["labeled"][:].any() and (g["label"][:] == 255).all()
    np.testing.assert_array_equal(np.asarray(g.attrs["K"]), K)
    np.testing.assert_allclose(np.asarray(g.attrs["T_base_camera"]), T_base_camera, atol=1e-9)
    if source == "rtabmap":
        np.testing.assert_allclose(np.asarray(g.attrs["T_base_camera"]), local, atol=1e-9)
    assert g.attrs["image_size"] == [640, 480]


# ------------------------------------------------------------------------------------------------ CLI


@pytest.fixture
def cli(tmp_path, monkeypatch):
    """A CliRunner in an empty folder (no params.yaml: defaults apply)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("COLUMNS", "200")  # rich tables: no folded cells
    return CliRunner()


def test_cli_list_topics(cli, simulated_bag, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")  # wide: the boxed table (at 80 columns it is fitted, see below)
    bag = simulated_bag("ros1")
    result = cli.invoke(app, ["extract", "--list-topics", str(bag)])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    expected = {
        TOPICS["color"]: "color",
        TOPICS["depth"]: "depth",
        TOPICS["camera_info"]: "camera_info",
        TOPICS["odom"]: "odom",
        TOPICS["imu"]: "imu",
        TOPICS["labels"]: "labels",
        TOPICS["ground_truth"]: "ground_truth",
        TOPICS["tf_static"]: "tf_static",
    }
    for topic, role in expected.items():
        (line,) = [ln for ln in lines if f" {topic} " in ln]
        cells = [c.strip() for c in line.strip("│┃ ").split("│")]
        assert cells[0] == topic and cells[-1] == role, line
    (odom_line,) = [ln for ln in lines if f" {TOPICS['odom']} " in ln]
    odom_cells = [c.strip() for c in odom_line.strip("│┃ ").split("│")]
    # 50 Hz odometry; the simulator's camera-odometry offset (simulate.sync) stretches the bag's span a little
    assert odom_cells[1] == "nav_msgs/msg/Odometry" and odom_cells[2] == "51" and abs(float(odom_cells[3]) - 50.0) < 1.0
    assert not (Path.cwd() / "data").exists()  # listing writes nothing
    assert "extract can use it: color image, depth (aligned to color), wheel odometry" in " ".join(
        result.stdout.split()
    )


def test_cli_list_topics_is_a_flag_over_every_bag_never_cut_at_80_columns(cli, simulated_bag, monkeypatch):
    """`extract BAG BAG --list-topics`: the flag takes no value, every bag gets its table, full topic and
    type names at an 80-column terminal, and --json gives the same as one object on stdout."""
    monkeypatch.setenv("COLUMNS", "80")
    first, second = simulated_bag("ros1"), simulated_bag("mcap")
    result = cli.invoke(app, ["extract", str(first), str(second), "--list-topics"])
    assert result.exit_code == 0, result.output
    assert f"topics of {first}" in result.stdout and f"topics of {second}" in result.stdout
    for topic in (TOPICS["odom"], TOPICS["camera_info"], TOPICS["depth"]):  # whole, once per bag's table
        assert len(re.findall(rf"(?<!\S){re.escape(topic)}(?!\S)", result.stdout)) == 2, topic
    assert re.search(r"(?<!\S)nav_msgs/msg/Odometry(?!\S)", result.stdout) and "…" not in result.stdout
    assert max(len(line) for line in result.stdout.splitlines()) <= 80  # fitted like every summary
    as_json = cli.invoke(app, ["extract", str(first), "--list-topics", "--json"])
    assert as_json.exit_code == 0, as_json.output
    (listed,) = json.loads(as_json.stdout).values()
    assert listed["usable"] and listed["verdict"].startswith("extract can use it")
    topics = listed["topics"]
    odom = next(t for t in topics if t["topic"] == TOPICS["odom"])
    assert odom["msgtype"] == "nav_msgs/msg/Odometry" and odom["role"] == "odom" and odom["count"] == 51
    missing = cli.invoke(app, ["extract", "--list-topics"])
    assert missing.exit_code == 2 and "name at least one bag" in missing.stderr


def test_cli_extract_a_folder(cli, simulated_bag, tmp_path):
    bags = simulated_bag("mcap").parent
    out = tmp_path / "out" / "raw.zarr"
    result = cli.invoke(app, ["extract", str(bags), "--out", str(out), "--workers", "1"])
    assert result.exit_code == 0, result.output
    assert f"extracted 1 recording(s) -> {out}" in result.stdout
    (row,) = [ln for ln in result.stdout.splitlines() if "field_0000_000" in ln]
    assert "15/15" in row and "100.0 %" in row and "200" in row and "yes" in row
    np.testing.assert_array_equal(the_group(out)["stamp_ns"][:].shape, (15,))


def test_cli_bad_bag_is_one_paragraph_exit_2(cli, tmp_path):
    bad = tmp_path / "broken.bag"
    bad.write_text("this is not a bag\n")
    out = tmp_path / "raw.zarr"
    result = cli.invoke(app, ["extract", str(bad), "--out", str(out), "--workers", "1"])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    # the error as one paragraph: one line, no traceback, and no half-full progress bar above it
    assert len(lines) == 1, lines
    err = lines[-1]
    assert err.startswith("error: "), lines
    assert str(bad) in err and "cannot be opened as a ROS bag" in err
    assert "Traceback" not in result.output and result.stdout == ""
    no_store_left(out)

    result = cli.invoke(app, ["extract", "--list-topics", str(bad)])
    assert (
        result.exit_code == 2 and "cannot be opened as a ROS bag" in result.stderr and "Traceback" not in result.output
    )


@needs_real
def test_cli_list_topics_of_a_real_bag_fits_and_says_it_is_unusable(cli, monkeypatch):
    """A real Husky bag (odometry, IMU, GPS; no camera): --list-topics fits 80 columns and says extract cannot use
    it, naming the missing roles and the params keys to set."""
    monkeypatch.setenv("COLUMNS", "80")
    bag = REAL / "robot_localization" / "test1.bag"
    result = cli.invoke(app, ["extract", "--list-topics", str(bag)])
    assert result.exit_code == 0, result.output
    assert max(len(line) for line in result.stdout.splitlines()) <= 80
    text = " ".join(result.stdout.split())
    assert "/husky_velocity_controller/odom" in text and "/imu/data" in text
    assert "extract cannot use it: it has no color image, depth (aligned to color) topic" in text
    assert "extract.topics.color, extract.topics.depth" in text
