"""croptrail predict's file outputs: the Foxglove-ready MCAP and the H.264 overlay video (tiny frames)."""

from __future__ import annotations

from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from data_schema.camera import Camera
from data_schema.storage.atomic import atomic_file
from stages.predict.mcap_out import OverlayMcapWriter, scaled_intrinsics
from stages.predict.overlay import OverlayError, default_colours
from stages.predict.video import OverlayVideoWriter

NAMES = ["background", "crop", "weed"]
CAMERA = Camera(
    K=np.array([[120.0, 0.0, 63.5], [0.0, 121.0, 47.5], [0.0, 0.0, 1.0]]),
    width=128,
    height=96,
    T_base_camera=np.eye(4),
    distortion=np.array([0.1, -0.02, 0.0, 0.0, 0.001]),
)
STAMPS = [1_700_000_000_000_000_000 + k * 66_666_667 for k in range(3)]
PREFIX = "/croptrail"


def frames(n: int, size: tuple[int, int] = (64, 48), rgb_size: tuple[int, int] = (128, 96), seed: int = 0):
    rng = np.random.default_rng(seed)
    (w, h), (rw, rh) = size, rgb_size
    for _ in range(n):
        yield (
            rng.integers(0, 256, (rh, rw, 3), dtype=np.uint8),
            rng.integers(0, len(NAMES), (h, w), dtype=np.uint8),
            rng.integers(0, 256, (h, w), dtype=np.uint8),
        )


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def write_mcap(path: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    added = list(frames(len(STAMPS)))
    with OverlayMcapWriter(path, CAMERA, NAMES) as writer:
        for stamp, (rgb, label, conf) in zip(STAMPS, added, strict=True):
            writer.add(stamp, rgb, label, conf)
    return added


# ------------------------------------------------------------------------------------------------------ palette
def test_default_palette_by_name_then_index() -> None:
    colours = default_colours(["background", "crop", "weed", "thing"])
    assert colours.dtype == np.uint8 and colours.shape == (4, 3)
    background, crop, weed, _ = colours.astype(int)
    assert background.max() < 80  # dark
    assert crop[1] > 150 and crop[1] > crop[0] + 100  # green
    assert weed[0] > 150 and weed[0] > weed[1] + 100  # red
    np.testing.assert_array_equal(default_colours(["soil", "crop"]), colours[:2])


# --------------------------------------------------------------------------------------------------------- MCAP
def test_mcap_reads_back_with_mcap_reader(tmp_path: Path) -> None:
    path = tmp_path / "overlay.mcap"
    added = write_mcap(path)
    assert leftovers(tmp_path) == ["overlay.mcap"]  # no temporary left
    seen: dict[str, list] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert message.log_time == message.publish_time
            stamp = decoded.header.stamp.sec * 1_000_000_000 + decoded.header.stamp.nanosec
            assert stamp == message.log_time
            seen.setdefault(channel.topic, []).append((schema.name, stamp, decoded))
    assert sorted(seen) == [f"{PREFIX}/{t}" for t in ("camera_info", "confidence", "label", "overlay")]
    types = {topic: {name for name, _, _ in rows} for topic, rows in seen.items()}
    assert types == {
        f"{PREFIX}/label": {"sensor_msgs/msg/Image"},
        f"{PREFIX}/overlay": {"sensor_msgs/msg/CompressedImage"},
        f"{PREFIX}/confidence": {"sensor_msgs/msg/Image"},
        f"{PREFIX}/camera_info": {"sensor_msgs/msg/CameraInfo"},
    }
    for rows in seen.values():
        assert [stamp for _, stamp, _ in rows] == STAMPS
    for (_, _, msg), (_, label, _) in zip(seen[f"{PREFIX}/label"], added, strict=True):
        assert (msg.encoding, msg.width, msg.height, msg.step) == ("mono8", 64, 48, 64)
        np.testing.assert_array_equal(np.frombuffer(bytes(msg.data), np.uint8).reshape(48, 64), label)
    for (_, _, msg), (_, _, conf) in zip(seen[f"{PREFIX}/confidence"], added, strict=True):
        np.testing.assert_array_equal(np.frombuffer(bytes(msg.data), np.uint8).reshape(48, 64), conf)
    for _, _, msg in seen[f"{PREFIX}/overlay"]:
        assert msg.format == "jpeg"
        image = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (48, 64, 3)
    _, _, info = seen[f"{PREFIX}/camera_info"][0]
    assert (info.width, info.height) == (64, 48)
    K = np.array(info.k).reshape(3, 3)
    # camera 128x96 -> label maps 64x48: focal lengths halved, centres (c + 0.5) / 2 - 0.5
    np.testing.assert_allclose(K, [[60.0, 0.0, 31.5], [0.0, 60.5, 23.5], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(np.array(info.p).reshape(3, 4)[:, :3], K)
    np.testing.assert_allclose(info.d, CAMERA.distortion)
    assert info.header.frame_id == "camera_color_optical_frame"


def test_mcap_reads_back_with_rosbags_anyreader(tmp_path: Path) -> None:
    path = tmp_path / "overlay.mcap"
    added = write_mcap(path)
    with AnyReader([path]) as reader:
        connections = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        assert connections == {
            f"{PREFIX}/label": ("sensor_msgs/msg/Image", 3),
            f"{PREFIX}/overlay": ("sensor_msgs/msg/CompressedImage", 3),
            f"{PREFIX}/confidence": ("sensor_msgs/msg/Image", 3),
            f"{PREFIX}/camera_info": ("sensor_msgs/msg/CameraInfo", 3),
        }
        labels, stamps = [], []
        for connection, timestamp, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == timestamp
            if connection.topic == f"{PREFIX}/label":
                labels.append(np.asarray(msg.data).reshape(msg.height, msg.width))
                stamps.append(timestamp)
            if connection.topic == f"{PREFIX}/camera_info":
                np.testing.assert_allclose(msg.k.reshape(3, 3), scaled_intrinsics(CAMERA, 64, 48))
    assert stamps == STAMPS
    for got, (_, label, _) in zip(labels, added, strict=True):
        np.testing.assert_array_equal(got, label)


def test_mcap_error_inside_with_leaves_nothing_and_keeps_old_file(tmp_path: Path) -> None:
    path = tmp_path / "overlay.mcap"
    path.write_bytes(b"earlier output")
    with pytest.raises(RuntimeError, match="boom"), OverlayMcapWriter(path, CAMERA, NAMES) as writer:
        rgb, label, conf = next(frames(1))
        writer.add(STAMPS[0], rgb, label, conf)
        raise RuntimeError("boom")
    assert leftovers(tmp_path) == ["overlay.mcap"]
    assert path.read_bytes() == b"earlier output"


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda r, lab, c: (r, np.full_like(lab, 3), c), "class id 3, but there are only 3 classes"),
        (lambda r, lab, c: (r, lab.astype(np.int32), c), "label must be uint8"),
        (lambda r, lab, c: (r, lab, c[:-1]), "must have the same size"),
        (lambda r, lab, c: (r[..., 0], lab, c), r"rgb must be uint8 \[H, W, 3\]"),
    ],
)
def test_mcap_bad_frames_are_clear_errors_and_write_nothing(tmp_path: Path, change, match) -> None:
    path = tmp_path / "overlay.mcap"
    with pytest.raises(OverlayError, match=match), OverlayMcapWriter(path, CAMERA, NAMES) as writer:
        writer.add(STAMPS[0], *change(*next(frames(1))))
    assert leftovers(tmp_path) == []


def test_mcap_bad_paths_and_arguments(tmp_path: Path) -> None:
    folder = tmp_path / "a_folder"
    folder.mkdir()
    (folder / "keep.txt").write_text("mine")
    with pytest.raises(OverlayError, match="is an existing folder"):
        OverlayMcapWriter(folder, CAMERA, NAMES)
    assert (folder / "keep.txt").read_text() == "mine"
    with pytest.raises(OverlayError, match=r"colours must be uint8 \[K, 3\]"):
        OverlayMcapWriter(tmp_path / "x.mcap", CAMERA, NAMES, colours=np.zeros((2, 3), np.uint8))
    with (
        pytest.raises(OverlayError, match="stamp_ns must be a non-negative integer"),
        OverlayMcapWriter(tmp_path / "y.mcap", CAMERA, NAMES) as writer,
    ):
        writer.add(1.5, *next(frames(1)))  # type: ignore[arg-type] (the wrong type is the test)
    assert leftovers(tmp_path) == ["a_folder"]


# -------------------------------------------------------------------------------------------------------- video
def read_video(path: Path) -> tuple[str, int, int, int, np.ndarray]:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
        return stream.codec_context.name, stream.width, stream.height, len(decoded), decoded[0]


def test_video_is_h264_with_every_frame(tmp_path: Path) -> None:
    path = tmp_path / "overlay.mp4"
    with OverlayVideoWriter(path, 15.0, NAMES) as video:
        for rgb, label, conf in frames(10, size=(32, 24), rgb_size=(64, 48)):
            video.add(rgb, label, conf)
    assert leftovers(tmp_path) == ["overlay.mp4"]
    codec, width, height, count, first = read_video(path)
    assert (codec, width, height, count) == ("h264", 3 * 64, 48, 10)


def test_video_legend_swatches_and_confidence_scale(tmp_path: Path) -> None:
    """Each class is a swatch of its exact colour on a darkened box (no colour-on-colour text), and
    the confidence panel carries a viridis bar from 1.0 (top) to 0 (bottom)."""
    from stages.predict.overlay import confidence_rgb

    with OverlayVideoWriter(tmp_path / "v.mp4", 15.0, NAMES) as video:
        rgb = np.full((240, 320, 3), 200, np.uint8)
        frame = video.compose(rgb, np.ones((240, 320), np.uint8), np.full((240, 320), 128, np.uint8))
        video.add(rgb, np.ones((240, 320), np.uint8), np.full((240, 320), 128, np.uint8))
    prediction, confidence = frame[:, 320:640], frame[:, 640:]
    colours = default_colours(NAMES)
    swatch_pixels = {tuple(int(c) for c in px) for px in prediction.reshape(-1, 3)}
    assert all(tuple(int(c) for c in colour) in swatch_pixels for colour in colours)
    column = confidence[:, -12]  # inside the bar, right edge
    top = next(y for y in range(240) if tuple(column[y]) == tuple(confidence_rgb(np.full((1, 1), 255, np.uint8))[0, 0]))
    bottom = max(y for y in range(240) if tuple(column[y]) == tuple(confidence_rgb(np.zeros((1, 1), np.uint8))[0, 0]))
    assert bottom - top > 120  # a bar over most of the panel's height, 1.0 above 0
    assert tuple(confidence[5, 5]) != tuple(column[top])  # the map itself (0.5) is not the bar's top


def test_video_panels_show_rgb_overlay_and_confidence(tmp_path: Path) -> None:
    """Flat frames: the left panel is the RGB, the middle the blend with the class colour, the right viridis."""
    path = tmp_path / "flat.mp4"
    rgb = np.full((48, 64, 3), 200, np.uint8)
    label = np.full((24, 32), 1, np.uint8)  # all crop
    conf = np.full((24, 32), 255, np.uint8)  # certain: viridis yellow
    with OverlayVideoWriter(path, 15.0, NAMES) as video:
        for _ in range(3):
            video.add(rgb, label, conf)
    _, _, _, _, first = read_video(path)
    left, middle, right = (first[8:-8, k * 64 + 8 : (k + 1) * 64 - 8].reshape(-1, 3).mean(0) for k in range(3))
    crop = default_colours(NAMES)[1].astype(float)
    np.testing.assert_allclose(left, 200, atol=6)
    np.testing.assert_allclose(middle, 0.5 * 200 + 0.5 * crop, atol=8)
    assert right[0] > 180 and right[1] > 180 and right[2] < 90  # yellow


def test_video_odd_size_is_padded_and_later_sizes_follow_the_first(tmp_path: Path) -> None:
    path = tmp_path / "odd.mkv"
    with OverlayVideoWriter(path, 10.0, NAMES) as video:
        for rgb, label, conf in frames(2, size=(16, 12), rgb_size=(33, 25)):
            video.add(rgb, label, conf)
        for rgb, label, conf in frames(1, size=(16, 12), rgb_size=(64, 48)):
            video.add(rgb, label, conf)
    codec, width, height, count, _ = read_video(path)
    assert (codec, width, height, count) == ("h264", 100, 26, 3)


def test_video_errors_write_nothing(tmp_path: Path) -> None:
    path = tmp_path / "overlay.mp4"
    with pytest.raises(RuntimeError, match="boom"), OverlayVideoWriter(path, 15.0, NAMES) as video:
        video.add(*next(frames(1)))
        raise RuntimeError("boom")
    with pytest.raises(OverlayError, match="no frame was added"), OverlayVideoWriter(path, 15.0, NAMES):
        pass
    with pytest.raises(OverlayError, match="class id 3"), OverlayVideoWriter(path, 15.0, NAMES) as video:
        rgb, label, conf = next(frames(1))
        video.add(rgb, np.full_like(label, 3), conf)
    with pytest.raises(OverlayError, match="unknown video suffix '.avi'"):
        OverlayVideoWriter(tmp_path / "x.avi", 15.0, NAMES)
    with pytest.raises(OverlayError, match="fps must be"):
        OverlayVideoWriter(path, 0.0, NAMES)
    (tmp_path / "folder.mp4").mkdir()
    with pytest.raises(OverlayError, match="is an existing folder"):
        OverlayVideoWriter(tmp_path / "folder.mp4", 15.0, NAMES)
    assert leftovers(tmp_path) == ["folder.mp4"]


# ------------------------------------------------------------------------------------------------------- atomic
def test_atomic_file_renames_on_success_and_removes_on_error(tmp_path: Path) -> None:
    dest = tmp_path / "sub" / "out.bin"
    with atomic_file(dest) as tmp:
        assert tmp.parent == dest.parent and tmp.name.startswith(".out.bin.tmp-")
        tmp.write_bytes(b"new")
    assert dest.read_bytes() == b"new"
    with pytest.raises(RuntimeError), atomic_file(dest) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError
    assert dest.read_bytes() == b"new"
    assert leftovers(dest.parent) == ["out.bin"]
