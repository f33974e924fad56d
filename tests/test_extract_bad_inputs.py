"""``croptrail extract`` on bad inputs: a clear error naming the file or topic, and nothing half-written.

Each bad bag is made from a tiny simulated one (``conftest.simulated_bag``) by copying it with one
defect (``conftest.rewrite_bag``). After every refused run neither the output store nor a temporary
sibling of it may exist, and an earlier store at the same path must be untouched.
"""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from conftest import no_store_left, rewrite_bag, snapshot
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore

from data_schema import open_store
from data_schema.errors import StoreError
from stages.extract import ExtractConfig, ExtractError, list_topics
from stages.extract import run as extract
from stages.simulate.recording import TOPICS

CUSTOM = "my_robot_msgs/msg/WheelTicks"
SEC = 1_000_000_000


def run_extract(bag: Path, out: Path, **config):
    return extract(ExtractConfig(inputs=[str(bag)], out=str(out), **config))


def refused(bag: Path, out: Path, *fragments: str, error: type[Exception] = ExtractError, **config) -> str:
    """Run extract, expect ``error`` whose message holds every fragment, and no output left behind."""
    with pytest.raises(error) as caught:
        run_extract(bag, out, **config)
    message = str(caught.value)
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in: {message}"
    assert "\n" not in message.strip()  # one paragraph
    no_store_left(out)
    return message


def header_stamp(msg) -> int:
    return int(msg.header.stamp.sec) * SEC + int(msg.header.stamp.nanosec)


def set_stamp(msg, stamp_ns: int):
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp_ns // SEC, stamp_ns % SEC
    return msg


def stamps_of(bag: Path, topic: str) -> np.ndarray:
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return np.array(
            [header_stamp(reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages(connections=conns)],
            np.int64,
        )


# ------------------------------------------------------------------------------------ unreadable input


@pytest.mark.parametrize(
    ("name", "why"), [("notes.bag", "File magic is invalid"), ("notes.txt", "Unrecognized storage format '.txt'")]
)
def test_not_a_bag(tmp_path, name, why):
    bad = tmp_path / name
    bad.write_text("this is a text file, not a recording\n" * 20)
    refused(bad, tmp_path / "raw.zarr", str(bad), "cannot be opened as a ROS bag", why)
    with pytest.raises(ExtractError, match="cannot be opened as a ROS bag"):
        list_topics(str(bad), ExtractConfig())


def test_truncated_ros1_bag(simulated_bag, tmp_path):
    bag = tmp_path / "cut.bag"
    data = simulated_bag("ros1").read_bytes()
    bag.write_bytes(data[: len(data) // 2])
    refused(bag, tmp_path / "raw.zarr", str(bag), "cannot be opened as a ROS bag", "rosbag reindex")


def test_missing_input_and_empty_folder(tmp_path):
    refused(tmp_path / "nope.bag", tmp_path / "raw.zarr", "nope.bag does not exist")
    (tmp_path / "empty").mkdir()
    refused(tmp_path / "empty", tmp_path / "raw.zarr", "empty holds no bags")


def test_two_bags_with_one_name(simulated_bag, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    shutil.copy(simulated_bag("ros1"), tmp_path / "a" / "run.bag")
    shutil.copy(simulated_bag("ros1"), tmp_path / "b" / "run.bag")
    with pytest.raises(ExtractError, match=r"same recording name \['run'\]"):
        extract(
            ExtractConfig(inputs=[str(tmp_path / "a"), str(tmp_path / "b")], out=str(tmp_path / "raw.zarr")),
        )
    no_store_left(tmp_path / "raw.zarr")


# ----------------------------------------------------------------------------------- missing streams


def test_bag_with_no_image_topics(simulated_bag, tmp_path):
    bag = rewrite_bag(
        simulated_bag("ros1"), tmp_path / "noimages.bag", drop=(TOPICS["color"], TOPICS["depth"], TOPICS["labels"])
    )
    refused(
        bag,
        tmp_path / "raw.zarr",
        str(bag),
        "has no color image topic",
        TOPICS["odom"],
        "extract.topics.color",
        "no depth image topic",
        "extract.topics.depth",  # both missing: both named at once
    )


def test_bag_with_colour_but_no_depth(simulated_bag, tmp_path):
    bag = rewrite_bag(simulated_bag("ros1"), tmp_path / "nodepth.bag", drop=(TOPICS["depth"],))
    refused(bag, tmp_path / "raw.zarr", str(bag), "no depth image topic", "extract.topics.depth")


def test_bag_without_odometry(simulated_bag, tmp_path):
    bag = rewrite_bag(simulated_bag("ros1"), tmp_path / "noodom.bag", drop=(TOPICS["odom"], TOPICS["ground_truth"]))
    refused(bag, tmp_path / "raw.zarr", str(bag), "no wheel odometry")


def test_role_override_naming_a_missing_topic(simulated_bag, tmp_path):
    refused(
        simulated_bag("ros1"),
        tmp_path / "raw.zarr",
        "'/wheels/odom' given for role 'odom' is not in the bag",
        topics={"odom": "/wheels/odom"},
    )


def test_missing_camera_info(simulated_bag, tmp_path):
    bag = rewrite_bag(simulated_bag("ros1"), tmp_path / "noinfo.bag", drop=(TOPICS["camera_info"],))
    refused(bag, tmp_path / "raw.zarr", str(bag), "no sensor_msgs/CameraInfo topic", "extract.K")


def test_missing_camera_info_with_intrinsics_from_params(simulated_bag, extracted_sim, tmp_path):
    """K from params instead: the extrinsics still come from /tf_static via the colour images' frame."""
    bag = rewrite_bag(simulated_bag("ros1"), tmp_path / "noinfo.bag", drop=(TOPICS["camera_info"],))
    reference = open_store(extracted_sim("ros1")[0]).group("field_0000_000")
    K = np.asarray(reference.attrs["K"]).tolist()
    (summary,) = run_extract(bag, tmp_path / "raw.zarr", K=K)
    group = open_store(tmp_path / "raw.zarr").group("noinfo")
    assert summary.frames == 15
    np.testing.assert_array_equal(group.attrs["K"], K)
    np.testing.assert_allclose(group.attrs["T_base_camera"], reference.attrs["T_base_camera"], atol=1e-12)
    assert group.attrs["image_size"] == [128, 96]
    np.testing.assert_array_equal(group["rgb"][:], reference["rgb"][:])


def test_no_extrinsics(simulated_bag, tmp_path):
    bag = rewrite_bag(simulated_bag("ros1"), tmp_path / "notf.bag", drop=(TOPICS["tf_static"],))
    refused(
        bag,
        tmp_path / "raw.zarr",
        str(bag),
        "no /tf_static chain from 'base_link' to the camera frame 'camera_color_optical_frame'",
        "extract.T_base_camera",
    )
    (summary,) = run_extract(bag, tmp_path / "given.zarr", T_base_camera=np.eye(4).tolist())
    assert summary.frames == 15
    np.testing.assert_array_equal(open_store(tmp_path / "given.zarr").group("notf").attrs["T_base_camera"], np.eye(4))


# ------------------------------------------------------------------------------- inconsistent content


def test_colour_and_depth_of_different_sizes(simulated_bag, tmp_path):
    def half(msg, k, receive_ns):
        full = np.frombuffer(np.asarray(msg.data).tobytes(), "<u2").reshape(msg.height, msg.width)
        small = np.ascontiguousarray(full[::2, ::2])
        msg.height, msg.width, msg.step = small.shape[0], small.shape[1], small.strides[0]
        msg.data = small.reshape(-1).view(np.uint8)
        return msg

    bag = rewrite_bag(simulated_bag("ros1"), tmp_path / "halfdepth.bag", edit={TOPICS["depth"]: half})
    refused(bag, tmp_path / "raw.zarr", str(bag), TOPICS["depth"], "64x48", "128x96", "aligned")


def test_unsorted_and_duplicate_colour_stamps(simulated_bag, tmp_path):
    source = simulated_bag("ros1")
    original = stamps_of(source, TOPICS["color"])

    def shuffle(msg, k, receive_ns):
        if k in (3, 4):  # swapped: out of order
            return set_stamp(msg, int(original[7 - k]))
        if k == 7:  # a second message with frame 6's stamp
            return set_stamp(msg, int(original[6]))
        return msg

    bag = rewrite_bag(source, tmp_path / "stamps.bag", edit={TOPICS["color"]: shuffle})
    (summary,) = run_extract(bag, tmp_path / "raw.zarr")
    assert summary.colour_messages == 15 and summary.frames == 14
    assert summary.dropped == {"duplicate color stamp": 1}
    joined = " ".join(summary.warnings)
    assert "color stamps" in joined and "out of order" in joined and "1 duplicate" in joined, summary.warnings

    group = open_store(tmp_path / "raw.zarr").group("stamps")
    expected = np.delete(original, 7)
    np.testing.assert_array_equal(group["stamp_ns"][:], expected)
    reference = open_store(run_reference(source, tmp_path)).group(source.stem)["rgb"][:]
    # frame k holds the colour message that carries stamp k: messages 4 and 3 swap places, message 7 is gone
    np.testing.assert_array_equal(group["rgb"][:], reference[[0, 1, 2, 4, 3, 5, 6, 8, 9, 10, 11, 12, 13, 14]])


def run_reference(source: Path, tmp_path: Path) -> Path:
    out = tmp_path / "reference.zarr"
    run_extract(source, out)
    return out


def test_odometry_gap_drops_the_frames_inside(simulated_bag, tmp_path):
    source = simulated_bag("ros1")
    colour = stamps_of(source, TOPICS["color"])
    odom = stamps_of(source, TOPICS["odom"])
    lo, hi = odom[0] + int(0.35 * SEC), odom[0] + int(0.65 * SEC)  # a 0.3 s hole (> odom_gap_s = 0.25 s)

    def gap(msg, k, receive_ns):
        return None if lo < header_stamp(msg) < hi else msg

    bag = rewrite_bag(source, tmp_path / "gap.bag", edit={TOPICS["odom"]: gap})
    kept_odom = odom[(odom <= lo) | (odom >= hi)]
    before, after = kept_odom[kept_odom <= lo][-1], kept_odom[kept_odom >= hi][0]
    assert after - before > 0.25 * SEC
    inside = (colour > before) & (colour < after)
    assert 3 <= inside.sum() <= 6

    (summary,) = run_extract(bag, tmp_path / "raw.zarr")
    assert summary.dropped == {"inside an odometry gap": int(inside.sum())}
    assert summary.frames == 15 - inside.sum()
    group = open_store(tmp_path / "raw.zarr").group("gap")
    np.testing.assert_array_equal(group["stamp_ns"][:], colour[~inside])
    np.testing.assert_array_equal(group["wheel/stamp_ns"][:], kept_odom)
    assert np.isfinite(group["wheel_pose"][:]).all()

    # a longer tolerance interpolates across the same hole
    (summary,) = run_extract(bag, tmp_path / "tolerant.zarr", odom_gap_s=0.5)
    assert summary.frames == 15 and summary.dropped == {}


def test_empty_time_range(simulated_bag, tmp_path):
    def later(msg, k, receive_ns):
        return set_stamp(msg, header_stamp(msg) + 1000 * SEC)

    bag = rewrite_bag(simulated_bag("ros1"), tmp_path / "shifted.bag", edit={TOPICS["odom"]: later})
    refused(
        bag, tmp_path / "raw.zarr", str(bag), "no frame is left", "'outside odometry coverage': 15", "do not overlap"
    )


# ------------------------------------------------------------------------- ROS2 types without definitions


def copy_to_ros2(source: Path, dst: Path, plugin: StoragePlugin) -> Path:
    """The simulated ROS2 bag copied with rosbags' writer, plus a topic of a custom type with no definition."""
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([source]) as reader:
        writer = Ros2Writer(dst, version=9, storage_plugin=plugin)
        writer.open()
        conns = {c.topic: writer.add_connection(c.topic, c.msgtype, typestore=typestore) for c in reader.connections}
        custom = writer.add_connection("/wheel_ticks", CUSTOM, msgdef="", rihs01="RIHS01_" + "ab" * 32)
        for k, (conn, receive_ns, raw) in enumerate(reader.messages()):
            writer.write(conns[conn.topic], receive_ns, raw)
            if k % 10 == 0:
                writer.write(custom, receive_ns, b"\x00\x01\x00\x00" + bytes(8))
        writer.close()
    return dst


@pytest.mark.slow
@pytest.mark.parametrize("style", ["humble", "jazzy", "iron", "rosbags"])
def test_sqlite3_bag_with_a_custom_type(simulated_bag, tmp_path, style):
    """What ``ros2 bag record`` writes for a type whose package it cannot find.

    Humble-era bags store no definitions at all (croptrail falls back to the ROS2 typestore and the
    custom topic is simply not used); rosbag2 since Iron stores an empty definition for that type
    (encoding 'unknown' in Iron, '' later; rosbags' own writer given msgdef='' says 'ros2msg'), which
    rosbags cannot open: croptrail must then name the type and say what to do.
    """
    bag = copy_to_ros2(simulated_bag("sqlite3"), tmp_path / "custom", StoragePlugin.SQLITE3)
    db = sqlite3.connect(next(bag.glob("*.db3")))
    if style == "humble":
        db.execute("DELETE FROM message_definitions")
    elif style in ("jazzy", "iron"):
        encoding = "" if style == "jazzy" else "unknown"
        db.execute(
            "UPDATE message_definitions SET encoding = ?, encoded_message_definition = '' WHERE topic_type = ?",
            (encoding, CUSTOM),
        )
    db.commit()
    db.close()
    out = tmp_path / "raw.zarr"
    if style == "humble":
        roles = {t.topic: t.role for t in list_topics(str(bag), ExtractConfig())}
        assert roles["/wheel_ticks"] is None and roles[TOPICS["color"]] == "color"
        (summary,) = run_extract(bag, out)
        assert summary.frames == 15
        return
    refused(bag, out, str(bag), CUSTOM, "no message definition", "ros2 bag convert")


@pytest.mark.parametrize("encoding", ["", "unknown"])
def test_mcap_bag_with_a_custom_type(simulated_bag, tmp_path, encoding):
    """rosbag2's MCAP plugin writes an empty schema for a type it has no definition of (encoding 'unknown' in Iron)."""
    source = next(simulated_bag("mcap").glob("*.mcap"))
    bag = tmp_path / "custom.mcap"
    with open(source, "rb") as src, open(bag, "wb") as dst:
        reader, writer = make_reader(src), McapWriter(dst)
        writer.start(profile="ros2", library="rosbag2")
        summary = reader.get_summary()
        schemas = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channels = {
            cid: writer.register_channel(c.topic, c.message_encoding, schemas[c.schema_id], c.metadata)
            for cid, c in summary.channels.items()
        }
        custom = writer.register_channel(
            "/wheel_ticks", "cdr", writer.register_schema(CUSTOM, encoding, b""), {"offered_qos_profiles": ""}
        )
        for k, (_, channel, message) in enumerate(reader.iter_messages(log_time_order=True)):
            if k % 10 == 0:
                writer.add_message(custom, message.log_time, b"\x00\x01\x00\x00" + bytes(8), message.log_time)
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    if encoding == "unknown":
        refused(bag, tmp_path / "raw.zarr", str(bag), f"no message definition for {CUSTOM}", "ros2 bag convert")
        return
    topics = {t.topic: t for t in list_topics(str(bag), ExtractConfig())}
    assert topics["/wheel_ticks"].msgtype == CUSTOM and topics["/wheel_ticks"].role is None
    assert topics["/wheel_ticks"].count > 0
    (summary,) = run_extract(bag, tmp_path / "raw.zarr")
    assert summary.name == "custom" and summary.frames == 15
    # asking for the custom topic in a role it cannot play is a clear error, not a traceback
    refused(
        bag,
        tmp_path / "bad.zarr",
        str(bag),
        "'/wheel_ticks' (role 'imu')",
        CUSTOM,
        "extract.topics.imu",
        topics={"imu": "/wheel_ticks"},
    )


# ---------------------------------------------------------------------------------------- output path


def test_output_holding_another_kind_of_store(simulated_bag, make_store, tmp_path):
    poses = make_store("poses", "data.zarr")
    before = snapshot(poses)
    with pytest.raises(StoreError, match=r"holds a croptrail 'poses' store.*croptrail refine"):
        run_extract(simulated_bag("ros1"), poses)
    assert snapshot(poses) == before
    assert open_store(poses).kind == "poses"
    assert sorted(p.name for p in poses.parent.iterdir()) == ["data.zarr"]


def test_output_that_is_not_a_store(simulated_bag, tmp_path):
    out = tmp_path / "mydir"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    with pytest.raises(StoreError, match="is not a croptrail store"):
        run_extract(simulated_bag("ros1"), out)
    assert (out / "thesis.tex").read_text() == "precious"


@pytest.mark.slow
def test_failed_run_keeps_the_previous_store(simulated_bag, tmp_path):
    out = tmp_path / "raw.zarr"
    run_extract(simulated_bag("ros1"), out)
    before = snapshot(out)
    broken = rewrite_bag(simulated_bag("ros1"), tmp_path / "in" / "noinfo.bag", drop=(TOPICS["camera_info"],))
    with pytest.raises(ExtractError, match="CameraInfo"):
        run_extract(broken, out)
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "raw.zarr"]
    assert list(open_store(out, "raw").groups) == ["field_0000_000"]

    # and a good run replaces it atomically
    good = rewrite_bag(simulated_bag("ros1"), tmp_path / "in2" / "fine.bag")
    run_extract(good, out)
    assert list(open_store(out, "raw").groups) == ["fine"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "in2", "raw.zarr"]
