"""The field preset looks like SB20: small plants on grey soil, in sun, with the robot's wheel in view.

Measured the way reference-notes.md measures real SB20 frames (stages.simulate.colour_stats), on a default recording
at the default size; the wheel's shadow geometry checked against brute force; bad growth-stage parameters refused at
params load, naming the key.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from rosbags.highlevel import AnyReader
from typer.testing import CliRunner

from data_schema.geometry import make_pose
from data_schema.raw import RawStore
from data_schema.spec import UNLABELED
from pipeline.cli import app
from stages.simulate import SimulateConfig, run
from stages.simulate.colour_stats import ACCEPTED, frame_colour
from stages.simulate.field import crop_spacing_m, weed_density_per_m2
from stages.simulate.recording import TOPICS
from stages.simulate.render import CylinderOccluder


@pytest.fixture(scope="module")
def default_field_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, float]]:
    """Recording 0 of the default field preset at the default 320x240, 1 s of it."""
    out = tmp_path_factory.mktemp("field") / "bags"
    summary = run(SimulateConfig.model_validate({"out": str(out), "recordings": 1, "duration": 1.0}))
    recording = summary.recordings[0]
    assert recording.class_shares is not None
    return Path(recording.path), recording.class_shares


def _colour_frames(bag: Path) -> list[np.ndarray]:
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == TOPICS["color"]]
        images = []
        for connection, _, raw in reader.messages(connections=connections):
            msg = reader.deserialize(raw, connection.msgtype)
            images.append(np.asarray(msg.data, np.uint8).reshape(msg.height, msg.width, 3))
    return images


@pytest.mark.slow
def test_a_default_field_recording_measures_like_sb20(default_field_recording: tuple[Path, dict[str, float]]) -> None:
    """Cover 2-10 %, shadow share >= 10 %, lit-soil L* 48-62, |R - B| <= 15, frame by frame (the old preset: 34 %
    cover, 0.9 % shadow, R - B 32 would fail every one of them). Frames the camera model's glare blob hit
    (colour.glare_probability, a nuisance SB20's sunny session does not show: saturated pixels) are set aside, and
    there must be few of them."""
    bag, _ = default_field_recording
    every = [frame_colour(image) for image in _colour_frames(bag)]
    stats = [s for s in every if s.saturated < 0.001]
    assert len(every) == 15 and len(stats) >= 12
    for key, (low, high) in ACCEPTED.items():
        values = np.array([getattr(s, key) for s in stats])
        inside = (values >= low) & (values <= high)
        assert inside.all(), f"{key}: {values.round(3).tolist()} not all within [{low}, {high}]"


def test_simulate_reports_a_class_balance_near_the_configured_cover(
    default_field_recording: tuple[Path, dict[str, float]],
) -> None:
    _, shares = default_field_recording
    assert set(shares) == {"background", "crop", "weed", "robot"}
    assert sum(shares.values()) == pytest.approx(1.0)
    cover = SimulateConfig().field.cover
    plants = (shares["crop"] + shares["weed"]) / (1.0 - shares["robot"])
    assert 0.5 * cover < plants < 2.0 * cover
    assert shares["crop"] > shares["weed"] > 0  # weeds: fewer and smaller than the crop
    assert 0.01 < shares["robot"] < 0.15


@pytest.mark.slow
def test_the_default_field_bag_carries_a_robot_mask_and_extract_stores_it(
    default_field_recording: tuple[Path, dict[str, float]], tmp_path: Path
) -> None:
    bag, _ = default_field_recording
    raw = tmp_path / "raw.zarr"
    result = CliRunner().invoke(app, ["extract", str(bag.parent), "--out", str(raw)])
    assert result.exit_code == 0, result.output
    (recording,) = RawStore.open(str(raw)).recordings()
    assert recording.robot_mask is not None
    mask = np.asarray(recording.robot_mask[:]).astype(bool)
    assert 0.01 < mask.mean() < 0.15 and mask[:, -1].any() and not mask[:, 0].any()
    labels = np.asarray(recording.label[:])[np.asarray(recording.labeled[:])]
    assert (labels[:, mask] == UNLABELED).all()  # ignored in training and scoring


def test_the_glasshouse_preset_keeps_its_diffuse_light_and_no_wheel() -> None:
    config = SimulateConfig.model_validate({"preset": "glasshouse"})
    assert config.colour.cast_shadows == 0.0 and not config.nuisances.robot.enabled
    field = SimulateConfig.model_validate({})
    assert field.colour.cast_shadows == 1.0 and field.nuisances.robot.enabled
    explicit = SimulateConfig.model_validate(
        {"colour": {"cast_shadows": 0.3}, "nuisances": {"robot": {"enabled": False}}}
    )
    assert explicit.colour.cast_shadows == 0.3 and not explicit.nuisances.robot.enabled


def test_the_cover_sets_the_crop_spacing_and_the_weed_density() -> None:
    sparse = SimulateConfig.model_validate({"field": {"cover": 0.02}}).field
    dense = SimulateConfig.model_validate({"field": {"cover": 0.08}}).field
    assert crop_spacing_m(sparse) == pytest.approx(4 * crop_spacing_m(dense))
    assert weed_density_per_m2(dense) == pytest.approx(4 * weed_density_per_m2(sparse))
    default = SimulateConfig().field
    assert 0.1 < crop_spacing_m(default) < 0.4  # sugar beet is sown 15-25 cm apart


@pytest.mark.parametrize(
    ("values", "key", "message"),
    [
        ({"field": {"cover": 0.0}}, "simulate.field.cover", "greater than 0"),
        ({"field": {"cover": 1.0}}, "simulate.field.cover", "less than 1"),
        ({"field": {"cover": -0.2}}, "simulate.field.cover", "greater than 0"),
        ({"field": {"crop_radius_m": 0.6}}, "field.crop_radius_m", "cannot fit the image"),
        ({"field": {"weed_radius_m": 0.5}}, "field.weed_radius_m", "cannot fit the image"),
        ({"nuisances": {"robot": {"reach": 1.0}}}, "simulate.nuisances.robot.reach", "less than or equal to 0.4"),
        ({"colour": {"sun_elevation_deg": [60, 40]}}, "sun_elevation_deg", "low <= high"),
    ],
)
def test_bad_growth_stage_and_wheel_parameters_are_refused_at_params_load(
    tmp_path: Path, values: dict, key: str, message: str
) -> None:
    import yaml

    with pytest.raises(ValidationError, match=message):
        SimulateConfig.model_validate(values)
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"simulate": values}))
    out = tmp_path / "bags"
    result = CliRunner().invoke(app, ["simulate", "--params", str(params), "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert key in result.output and message in result.output
    assert not out.exists()


def _brute_force_hits(cylinder: CylinderOccluder, origin: np.ndarray, direction: np.ndarray) -> bool:
    s = np.linspace(0.0, 5.0, 20001)[:, None]
    local = (origin + s * direction - cylinder.T_world_cylinder[:3, 3]) @ cylinder.T_world_cylinder[:3, :3]
    inside = (local[:, 0] ** 2 + local[:, 2] ** 2 <= cylinder.radius**2) & (np.abs(local[:, 1]) <= cylinder.half_length)
    return bool(inside.any())


@settings(max_examples=150, deadline=None)
@given(
    origin=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
    azimuth=st.floats(0, 2 * np.pi),
    elevation=st.floats(-1.4, 1.4),
)
def test_the_wheel_shadow_test_agrees_with_sampling_the_ray(
    origin: tuple[float, float, float], azimuth: float, elevation: float
) -> None:
    cylinder = CylinderOccluder(make_pose(np.eye(3), [0.1, -0.2, 0.3]), 0.3, 0.075)
    o = np.asarray(origin)
    d = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    local = (o - cylinder.T_world_cylinder[:3, 3]) @ cylinder.T_world_cylinder[:3, :3]
    near_surface = abs(np.hypot(local[0], local[2]) - 0.3) < 0.01 or abs(abs(local[1]) - 0.075) < 0.01
    if near_surface:  # sampling cannot decide grazing starts
        return
    assert bool(cylinder.blocks(o[None], d)[0]) == _brute_force_hits(cylinder, o, d)
