"""Shared fixtures: tiny but valid stores of every kind, written through ``data_schema.create_store``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zarr

from data_schema import create_store

#: Tiny shapes: 5 frames of 32x24 pixels, 7 native-rate wheel samples, 3 samples of 3 frames (2 pairs).
FRAMES, HEIGHT, WIDTH = 5, 24, 32
WHEEL_SAMPLES = 7
SAMPLES, LENGTH = 3, 3
PAIRS = LENGTH - 1

K = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
T_BASE_CAMERA = np.array([[0.0, 0.0, 1.0, 0.2], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.9], [0.0, 0.0, 0.0, 1.0]])


def _poses(n: int, step: float = 0.1) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step
    return poses


def _stamps(n: int, period_ns: int = 66_666_667) -> np.ndarray:
    return 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * period_ns


def write_raw(
    path: Path, recordings: tuple[str, ...] = ("rec0",), frames: int = FRAMES, shard_frames: int = 32
) -> Path:
    rng = np.random.default_rng(0)
    with create_store(path, "raw", provenance={"inputs": ["synthetic.bag"], "config": {"fps": 15}}) as writer:
        for name in recordings:
            group = writer.group(
                name,
                attrs={
                    "K": K,
                    "distortion": np.zeros(5),
                    "image_size": [WIDTH, HEIGHT],
                    "T_base_camera": T_BASE_CAMERA,
                    "class_names": ["soil", "crop", "weed"],
                    "frame_ids": {"camera": "camera_color_optical_frame"},
                    "topics": {"rgb": "/camera/color/image_raw"},
                },
            )
            writer.write_array(group, "stamp_ns", _stamps(frames))
            writer.write_array(
                group,
                "rgb",
                rng.integers(0, 256, (frames, HEIGHT, WIDTH, 3), dtype=np.uint8),
                shard_frames=shard_frames,
            )
            writer.write_array(
                group,
                "depth",
                rng.integers(0, 5000, (frames, HEIGHT, WIDTH), dtype=np.uint16),
                shard_frames=shard_frames,
            )
            writer.write_array(
                group, "label", np.full((frames, HEIGHT, WIDTH), 255, np.uint8), shard_frames=shard_frames
            )
            writer.write_array(group, "labeled", np.arange(frames) % 2 == 0)
            writer.write_array(group, "wheel_pose", _poses(frames))
            writer.write_array(group, "wheel/stamp_ns", _stamps(WHEEL_SAMPLES, 50_000_000))
            writer.write_array(group, "wheel/pose", _poses(WHEEL_SAMPLES, 0.07))
    return path


def write_poses(path: Path) -> Path:
    with create_store(path, "poses", provenance={"inputs": ["raw.zarr"]}) as writer:
        group = writer.group("rec0", attrs={"T_base_camera": T_BASE_CAMERA})
        writer.write_array(group, "stamp_ns", _stamps(FRAMES))
        writer.write_array(group, "wheel", _poses(FRAMES))
        writer.write_array(group, "refined", _poses(FRAMES, 0.101))
        writer.write_array(group, "pair/source", np.arange(FRAMES - 1))
        writer.write_array(group, "pair/target", np.arange(1, FRAMES))
        writer.write_array(group, "pair/fitness", np.full(FRAMES - 1, 0.9))
        writer.write_array(group, "pair/rmse", np.full(FRAMES - 1, 0.004))
        writer.write_array(group, "pair/status", np.zeros(FRAMES - 1))
    return path


def write_sequences(path: Path) -> Path:
    with create_store(
        path, "sequences", root_attrs={"recordings": ["rec0"], "splits": ["train", "val", "test"]}
    ) as writer:
        for spacing in ("regular", "random"):
            group = writer.group(spacing, attrs={"delta_max": 4, "seed": 0, "length": LENGTH})
            writer.write_array(group, "recording", np.zeros(SAMPLES))
            writer.write_array(group, "frames", np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]]))
            writer.write_array(group, "split", np.array([0, 1, 2]))
            writer.write_array(group, "variant", np.zeros(SAMPLES))
    return path


def write_registration(path: Path) -> Path:
    with create_store(path, "registration", root_attrs={"recordings": ["rec0"]}) as writer:
        group = writer.group("wheel/regular", attrs={"pose_source": "wheel", "spacing": "regular"})
        shift = writer.write_array(group, "shift", np.full((SAMPLES, PAIRS, HEIGHT, WIDTH, 2), 16, np.int16))
        shift.attrs["scale_factor"] = 1 / 32  # fixed point: 16 / 32 = 0.5 px
        writer.write_array(group, "target_depth", np.full((SAMPLES, PAIRS, HEIGHT, WIDTH), 1000, np.uint16))
        writer.write_array(group, "valid_fraction", np.ones((SAMPLES, PAIRS), np.float32))
        writer.write_array(group, "recording", np.zeros(SAMPLES))
        writer.write_array(group, "frames", np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]]))
    return path


def write_predictions(path: Path) -> Path:
    from data_schema.predictions import PredictedModel, PredictionsAttrs, PredictionsRootAttrs

    model = PredictedModel("unet", "checkpoints/unet", "best.ckpt", "0123456789abcdef", [WIDTH, HEIGHT])
    with create_store(path, "predictions", root_attrs=PredictionsRootAttrs(model)) as writer:
        group = writer.group(
            "rec0", attrs=PredictionsAttrs(["soil", "crop", "weed"], [WIDTH, HEIGHT], FRAMES, pose_source=None)
        )
        writer.write_array(group, "stamp_ns", _stamps(FRAMES))
        writer.write_array(group, "label", np.zeros((FRAMES, HEIGHT, WIDTH), np.uint8))
        writer.write_array(group, "confidence", np.full((FRAMES, HEIGHT, WIDTH), 255, np.uint8))
    return path


WRITERS: dict[str, Callable[[Path], Path]] = {
    "raw": write_raw,
    "poses": write_poses,
    "sequences": write_sequences,
    "registration": write_registration,
    "predictions": write_predictions,
}

#: The leaf group each builder writes (checked by the store and CLI tests).
FIRST_GROUP = {
    "raw": "rec0",
    "poses": "rec0",
    "sequences": "random",
    "registration": "wheel/regular",
    "predictions": "rec0",
}


@pytest.fixture
def make_store(tmp_path: Path) -> Callable[..., Path]:
    """``make_store(kind, name=None)``: a small valid store of that kind under ``tmp_path``; returns its path."""

    def build(kind: str, name: str | None = None) -> Path:
        return WRITERS[kind](tmp_path / (name or f"{kind}.zarr"))

    return build


@pytest.fixture
def raw_store(make_store: Callable[..., Path]) -> Path:
    return make_store("raw")


def snapshot(path: Path) -> dict[str, bytes]:
    """Every file under ``path`` with its bytes: compare two snapshots to prove nothing changed."""
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


def set_root_meta(path: Path, **changes: object) -> None:
    """Edit ``attrs['croptrail']`` of an existing store (e.g. ``version=2``), as a hand edit or another tool would."""
    root = zarr.open_group(str(path), mode="r+")
    meta = dict(root.attrs["croptrail"])
    meta.update(changes)
    root.attrs["croptrail"] = meta


def rewrite_array(
    path: Path, group: str, name: str, data: np.ndarray, dims: tuple[str, ...], units: str | None
) -> None:
    """Replace one array of a store behind croptrail's back (keeping dims and units unless told otherwise)."""
    target = zarr.open_group(str(path / group), mode="r+")
    array = target.create_array(name, shape=data.shape, dtype=data.dtype, dimension_names=list(dims), overwrite=True)
    array[...] = data
    if units is not None:
        array.attrs["units"] = units


# ------------------------------------------------------------------------------------------------------
# croptrail extract: tiny simulated bags (one per format, simulated once per session) and bag surgery
# ------------------------------------------------------------------------------------------------------

#: The simulated recordings of the extract tests: 15 frames of 128x96 in one second (labels on frames 0 and 10).
SIM_SIZE = {"recordings": 1, "duration": 1.0, "width": 128, "height": 96, "fps": 15.0, "label_every": 10}


@pytest.fixture(scope="session")
def simulated_bag(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """``simulated_bag(fmt="ros1", jpeg=False)``: the bag of a tiny simulated field recording (seed 0).

    Each (format, jpeg) pair is simulated once per session; the bag lies in a folder of its own beside
    the simulator's ``simulation.json``. Tests must not modify it (copy or :func:`rewrite_bag` it).
    """
    from stages.simulate import SimulateConfig
    from stages.simulate import run as simulate
    from stages.simulate.config import ColourNoise

    cache: dict[tuple[str, bool], Path] = {}

    def get(fmt: str = "ros1", jpeg: bool = False) -> Path:
        key = (fmt, jpeg)
        if key not in cache:
            out = tmp_path_factory.mktemp(f"sim-{fmt}{'-jpeg' if jpeg else ''}") / "bags"
            config = SimulateConfig(out=str(out), format=fmt, colour=ColourNoise(jpeg=jpeg), **SIM_SIZE)
            summary = simulate(config)
            cache[key] = Path(summary.recordings[0].path)
        return cache[key]

    return get


@pytest.fixture(scope="session")
def extracted_sim(
    simulated_bag: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory
) -> Callable[..., tuple[Path, list]]:
    """``extracted_sim(fmt="ros1", jpeg=False)``: (raw.zarr path, summaries) of the simulated bag, once per session."""
    from stages.extract import ExtractConfig
    from stages.extract import run as extract

    cache: dict[tuple[str, bool], tuple[Path, list]] = {}

    def get(fmt: str = "ros1", jpeg: bool = False) -> tuple[Path, list]:
        key = (fmt, jpeg)
        if key not in cache:
            out = tmp_path_factory.mktemp(f"raw-{fmt}{'-jpeg' if jpeg else ''}") / "raw.zarr"
            summaries = extract(ExtractConfig(inputs=[str(simulated_bag(fmt, jpeg))], out=str(out)))
            cache[key] = (out, summaries)
        return cache[key]

    return get


def rewrite_bag(
    src: Path,
    dst: Path,
    drop: tuple[str, ...] = (),
    edit: dict[str, Callable[..., object]] | None = None,
) -> Path:
    """Copy a ROS1 bag message by message with rosbags, leaving out the ``drop`` topics.

    ``edit`` maps a topic to ``fn(msg, k, receive_ns)`` (``k``: the message's index on its topic), called
    with the deserialised message; it returns the message to write (the same one changed, or a new one),
    ``None`` to leave it out, or ``(receive_ns, msg)`` to move it in the bag as well. Connections keep
    their definitions, md5sums, caller ids and latching.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer

    edit = edit or {}
    dst.parent.mkdir(parents=True, exist_ok=True)
    with AnyReader([src]) as reader:
        if reader.is2:
            raise ValueError(f"rewrite_bag copies ROS1 bags only, {src} is a ROS2 bag")
        writer = Writer(dst)
        writer.open()
        try:
            out = {}
            for conn in reader.connections:
                if conn.topic in drop or conn.topic in out:
                    continue
                out[conn.topic] = writer.add_connection(
                    conn.topic,
                    conn.msgtype,
                    msgdef=conn.msgdef.data,
                    md5sum=conn.digest,
                    callerid=getattr(conn.ext, "callerid", None),
                    latching=getattr(conn.ext, "latching", None),
                )
            counts: dict[str, int] = {}
            for conn, receive_ns, raw in reader.messages():
                if conn.topic in drop:
                    continue
                k = counts.get(conn.topic, 0)
                counts[conn.topic] = k + 1
                if conn.topic in edit:
                    result = edit[conn.topic](reader.deserialize(raw, conn.msgtype), k, receive_ns)
                    if result is None:
                        continue
                    if isinstance(result, tuple):
                        receive_ns, result = result
                    raw = reader.typestore.serialize_ros1(result, conn.msgtype)
                writer.write(out[conn.topic], receive_ns, raw)
        finally:
            writer.close()
    return dst


def no_store_left(out: Path) -> None:
    """Assert a failed run left neither the store nor a temporary sibling of it behind."""
    assert not out.exists(), f"{out} was written although the run failed"
    leftovers = sorted(p.name for p in out.parent.glob(f".{out.name}.*"))
    assert leftovers == [], f"temporary directories left behind: {leftovers}"


# ------------------------------------------------------------------------------------------------------
# croptrail sequences / register: one small simulated field recording with labels every 5 frames
# ------------------------------------------------------------------------------------------------------

#: 15 frames of 320x240 in one second, labelled on frames 0, 5 and 10 (the registration tests).
REG_SIM_SIZE = {"recordings": 1, "duration": 1.0, "width": 320, "height": 240, "fps": 15.0, "label_every": 5}


@pytest.fixture(scope="session")
def registration_sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """raw.zarr of one simulated field recording (seed 0, default sensor noise), extracted once per session."""
    from stages.extract import ExtractConfig
    from stages.extract import run as extract
    from stages.simulate import SimulateConfig
    from stages.simulate import run as simulate

    base = tmp_path_factory.mktemp("registration-sim")
    from stages.simulate.config import CalibrationError

    # exact ground truth for the registration checks: the published calibration is the true one here
    simulate(
        SimulateConfig(
            out=str(base / "bags"),
            calibration=CalibrationError(
                mount_rotation_deg=0, mount_translation_m=0, focal_error=0, principal_point_error=0
            ),
            **REG_SIM_SIZE,
        ),
    )
    out = base / "raw.zarr"
    extract(ExtractConfig(inputs=[str(base / "bags")], out=str(out)))
    return out


from s3_server import s3_bucket, s3_server  # noqa: E402,F401  (fixtures: a moto S3 server and a fresh bucket)

#: Fixtures that build a pipeline or train models (10-100 s each on the 2-core machine): every test that uses one is
#: `slow` (pyproject.toml's markers), so that `make test-fast` never pays for them.
SLOW_FIXTURES = frozenset({"setup", "study", "evaluated", "streamed", "trained", "registered", "glass", "tiny"})


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
