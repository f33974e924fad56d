"""Field nuisances on random frames: each writes exactly the pixels it changed into the bag's affected
mask, switching one on changes nothing else, and extract carries the mask and the robot mask into raw.zarr."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import no_store_left, rewrite_bag
from pydantic import ValidationError
from rosbags.highlevel import AnyReader
from typer.testing import CliRunner

from data_schema.raw import AFFECTED_BITS, RawStore
from data_schema.spec import UNLABELED
from pipeline.cli import app
from stages.extract import ExtractConfig, ExtractError
from stages.extract import run as extract
from stages.extract.discovery import assign_roles
from stages.simulate import SimulateConfig, run
from stages.simulate.config import Nuisances
from stages.simulate.nuisances import affected_mask, schedule, smeared
from stages.simulate.recording import TOPICS

TINY = {"recordings": 1, "duration": 1.0, "width": 96, "height": 64, "fps": 15.0, "label_every": 3}
ALL_ON = {
    "colour": {"cast_shadows": 1.0, "glare_probability": 0.0},
    "nuisances": {
        "glare": {"probability": 0.4},
        "blur": {"probability": 0.2, "frames": 2},
        "exposure": {"probability": 0.2, "frames": 2},
        "robot": {"enabled": True},
    },
}


def _images(bag: Path) -> dict[str, list[np.ndarray]]:
    out: dict[str, list[np.ndarray]] = {}
    with AnyReader([bag]) as reader:
        for conn, _, raw in reader.messages():
            if conn.msgtype != "sensor_msgs/msg/Image":
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            channels = 3 if msg.encoding == "rgb8" else 1
            dtype = np.uint16 if msg.encoding == "16UC1" else np.uint8
            image = (
                np.frombuffer(bytes(msg.data), dtype)
                .reshape(msg.height, msg.width, channels)
                .squeeze(-1 if channels == 1 else None)
            )
            out.setdefault(conn.topic, []).append(image)
    return out


def _simulate(tmp_path: Path, variant: str | None, name: str, **extra: object) -> Path:
    config = SimulateConfig.model_validate({**TINY, **ALL_ON, **extra, "variant": variant, "out": str(tmp_path / name)})
    return Path(run(config).recordings[0].path)


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"nuisances": {"glare": {"probability": 1.5}}}, "less than or equal to 1"),
        ({"nuisances": {"blur": {"probability": -0.1}}}, "greater than or equal to 0"),
        ({"nuisances": {"exposure": {"probability": 2}}}, "less than or equal to 1"),
        ({"nuisances": {"blur": {"min_px": 20, "max_px": 5}}}, "must not exceed"),
        ({"nuisances": {"exposure": {"min_stops": 3, "max_stops": 1}}}, "must not exceed"),
        ({"nuisances": {"glare": {"min_coverage": 0.4, "max_coverage": 0.2}}}, "must not exceed"),
        ({"nuisances": {"robot": {"side": "top"}}}, "'right' or 'left'"),
        ({"nuisances": {"robot": {"reach": 0.6}}}, "less than or equal to 0.4"),
        ({"nuisances": {"robot": {"reach": 0.0}}}, "greater than 0"),
        ({"colour": {"sun_direction": [0, 0, 0]}}, "not a direction"),
        ({"colour": {"sun_direction": [1, 0, -0.5]}}, "below the horizon"),
        ({"variant": "rain"}, "clean"),
    ],
)
def test_bad_nuisance_parameters_are_refused_at_params_load(values: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        SimulateConfig.model_validate(values)


def test_a_bad_nuisance_probability_is_a_clear_cli_error_and_writes_nothing(tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text("simulate:\n  nuisances:\n    glare: {probability: 1.2}\n")
    out = tmp_path / "bags"
    result = CliRunner().invoke(app, ["simulate", "--params", str(params), "--out", str(out)])
    assert result.exit_code != 0
    assert "nuisances.glare.probability" in result.output and "1" in result.output
    assert not out.exists()


def test_the_simulator_s_nuisances_are_the_raw_store_s_affected_flags() -> None:
    from typing import get_args

    from stages.simulate.config import NUISANCES, Variant

    assert tuple(AFFECTED_BITS) == NUISANCES
    assert set(get_args(Variant)) == {"clean", *NUISANCES}


def test_schedule_draws_bursts_of_the_configured_length_at_the_configured_rate() -> None:
    off = schedule(Nuisances(), 200, 640, np.random.default_rng(0))
    assert not any(f.blurred or f.exposure_log or f.glare for f in off)
    config = Nuisances.model_validate({"blur": {"probability": 0.1, "frames": 3}, "exposure": {"probability": 1.0}})
    plan = schedule(config, 3000, 640, np.random.default_rng(1))
    blurred = np.array([f.blurred for f in plan])
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, blurred.astype(int), 0])))[::2]
    assert set(runs) <= {3, 6, 9, 12}  # bursts of 3 frames (back to back ones merge)
    assert 0.18 < blurred.mean() < 0.32  # 0.1 * 3 / (1 + 0.1 * 2) = 0.25 of the frames
    assert all(abs(abs(f.exposure_log) - 0) > 0 for f in plan)  # probability 1: every frame jumped
    stops = np.abs([f.exposure_log for f in plan]) / np.log(2)
    assert stops.min() >= 1.0 - 1e-9 and stops.max() <= 2.0 + 1e-9


def test_smeared_marks_exactly_the_pixels_whose_streak_crosses_a_class_boundary() -> None:
    label = np.zeros((40, 60), np.uint8)
    label[:, 30:] = 1
    mask = smeared(label, (8.0, 0.0))
    cols = np.flatnonzero(mask.any(0))
    assert cols.min() >= 25 and cols.max() <= 34 and mask[:, 29].all() and mask[:, 30].all()
    assert not smeared(np.zeros((20, 20), np.uint8), (8.0, 0.0)).any()  # one class: nothing is mixed
    flags = affected_mask(None, None, mask, True, None, label.shape)
    assert (flags & AFFECTED_BITS["exposure"]).all() and ((flags & AFFECTED_BITS["blur"]) > 0).sum() == mask.sum()


@pytest.mark.slow
def test_each_nuisance_changes_only_its_frames_and_says_where(tmp_path: Path) -> None:
    """The clean and the corrupted data set of one seed are the same recording but for the nuisance: depth, labels
    and odometry are identical, and every colour frame the nuisance did not touch is bit-identical too."""
    clean = _images(_simulate(tmp_path, "clean", "clean"))
    assert TOPICS["affected"] not in clean and TOPICS["robot_mask"] not in clean
    for variant in ("glare", "exposure", "blur"):
        bag = _images(_simulate(tmp_path, variant, variant))
        assert all(np.array_equal(a, b) for a, b in zip(bag[TOPICS["depth"]], clean[TOPICS["depth"]], strict=True))
        assert all(np.array_equal(a, b) for a, b in zip(bag[TOPICS["labels"]], clean[TOPICS["labels"]], strict=True))
        bit = AFFECTED_BITS[variant]
        touched = 0
        for rgb, base, flags in zip(bag[TOPICS["color"]], clean[TOPICS["color"]], bag[TOPICS["affected"]], strict=True):
            assert not (flags & ~np.uint8(bit)).any()  # no other nuisance's bit
            if not (flags & bit).any():
                assert np.array_equal(rgb, base), variant
                continue
            touched += 1
            if variant == "glare":  # the flagged pixels are the saturated patch
                patch = (flags & bit) > 0
                assert (rgb[patch] == 255).all() and patch.mean() > 0.1
            if variant == "exposure":
                assert (flags & bit).all() and not np.array_equal(rgb, base)
        assert touched > 0, variant


@pytest.mark.slow
def test_shadow_flags_the_darkened_pixels_and_the_robot_mask_is_published(tmp_path: Path) -> None:
    shadow = _images(_simulate(tmp_path, "shadow", "shadow"))
    clean = _images(_simulate(tmp_path, "clean", "clean"))
    flags = np.stack(shadow[TOPICS["affected"]])
    assert set(np.unique(flags)) <= {0, AFFECTED_BITS["shadow"]} and (flags > 0).mean() > 0.02
    sunny = np.stack(shadow[TOPICS["color"]]).astype(float).mean(-1)
    plain = np.stack(clean[TOPICS["color"]]).astype(float).mean(-1)
    shaded = flags > 0
    assert np.median(sunny[shaded] / np.maximum(plain[shaded], 1)) < 0.5  # in the shadow: much darker
    robot = _images(_simulate(tmp_path, "robot", "robot"))
    (mask,) = robot[TOPICS["robot_mask"]]
    wheel = mask > 0
    # SB20's wheel: at the right edge, in the lower half, a few per cent of the frame
    assert 0.01 < wheel.mean() < 0.15 and wheel[:, -1].any() and not wheel[:, 0].any()
    rows = np.flatnonzero(wheel.any(axis=1))
    assert rows.mean() > wheel.shape[0] / 2
    for flags in robot[TOPICS["affected"]]:
        assert np.array_equal(flags > 0, wheel)


@pytest.mark.slow
def test_extract_carries_the_affected_flags_and_the_robot_mask_into_raw(tmp_path: Path) -> None:
    bags = tmp_path / "bags"
    params = tmp_path / "params.yaml"
    params.write_text(
        "simulate:\n  recordings: 1\n  duration: 1.0\n  width: 96\n  height: 64\n  label_every: 3\n"
        "  nuisances:\n    robot: {enabled: true}\n    glare: {probability: 0.5}\n"
    )
    runner = CliRunner()
    result = runner.invoke(app, ["simulate", "--params", str(params), "--out", str(bags)])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["extract", str(bags), "--out", str(tmp_path / "raw.zarr"), "--params", str(params)])
    assert result.exit_code == 0, result.output
    assert "robot mask" in result.output
    published = _images(next(bags.glob("*.bag")))
    rec = RawStore.open(str(tmp_path / "raw.zarr")).recordings()[0]
    assert rec.affected is not None and rec.robot_mask is not None
    assert np.array_equal(np.asarray(rec.affected[:]), np.stack(published[TOPICS["affected"]]))
    robot = np.asarray(rec.robot_mask[:])
    assert np.array_equal(robot, published[TOPICS["robot_mask"]][0] > 0)
    labels = np.asarray(rec.label[:])[np.asarray(rec.labeled[:])]
    assert (labels[:, robot] == UNLABELED).all()  # robot parts are not annotated, as the published layout does
    assert (labels[:, ~robot] != UNLABELED).all()


def test_masks_are_never_mistaken_for_labels_or_colour() -> None:
    image = "sensor_msgs/msg/Image"
    topics = {
        "/camera/color/image_raw": image,
        "/camera/aligned_depth_to_color/image_raw": "sensor_msgs/msg/Image",
        "/camera/robot_mask": image,
        "/ground_truth/affected": image,
        "/odom": "nav_msgs/msg/Odometry",
    }
    roles = assign_roles(topics)
    assert "labels" not in roles  # a robot mask is not an annotation
    assert roles["color"] == "/camera/color/image_raw"
    assert roles["robot_mask"] == "/camera/robot_mask" and roles["affected"] == "/ground_truth/affected"


def test_a_robot_mask_of_the_wrong_size_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    source = _simulate(tmp_path, "robot", "robot")

    def half(msg, k, receive_ns):  # noqa: ANN001, ANN202  # rewrite_bag's edit callback
        full = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width)
        small = np.ascontiguousarray(full[::2, ::2])
        msg.height, msg.width, msg.step = small.shape[0], small.shape[1], small.strides[0]
        msg.data = small.reshape(-1)
        return msg

    bag = rewrite_bag(source, tmp_path / "bad" / "half_mask.bag", edit={TOPICS["robot_mask"]: half})
    out = tmp_path / "raw.zarr"
    with pytest.raises(ExtractError) as caught:
        extract(ExtractConfig(inputs=[str(bag)], out=str(out)))
    message = str(caught.value)
    assert TOPICS["robot_mask"] in message and "48x32" in message and "96x64" in message and "mono8" in message
    no_store_left(out)


def test_one_topic_for_two_image_roles_is_refused(tmp_path: Path) -> None:
    bags = tmp_path / "bags"
    run(SimulateConfig.model_validate({**TINY, "out": str(bags)}))
    out = tmp_path / "raw.zarr"
    with pytest.raises(ExtractError, match="both 'color' and 'robot_mask'"):
        extract(ExtractConfig(inputs=[str(bags)], out=str(out), topics={"robot_mask": TOPICS["color"]}))
    no_store_left(out)
