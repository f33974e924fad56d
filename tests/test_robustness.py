"""``croptrail robustness``: trained ST models scored with Δ swapped at test time, and the controls."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from train_helpers import build_stores, tiny_config

from models.trained.controls import RegistrationControl, derangement, shift_error
from stages.robustness import RobustnessConfig, RobustnessError
from stages.robustness import run as robustness
from stages.train import run as train

EXPERIMENTS = ("st-atte-random-refined", "t-atte-random", "unet-random")


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("robustness")
    stores = build_stores(base / "stores", sources=("wheel", "refined", "gt"))
    for name in EXPERIMENTS:
        train(tiny_config(stores, base / "checkpoints" / name / "seed0", name, max_train_batches=1))
    return {**stores, "checkpoints": base / "checkpoints", "base": base}


def config(setup: dict[str, Path], **kwargs: object) -> RobustnessConfig:
    values = {
        "experiments": ["st-atte-random-refined"],
        "baselines": ["t-atte-random", "unet-random"],
        "raw": str(setup["raw"]),
        "sequences": str(setup["sequences"]),
        "registration": str(setup["registration"]),
        "poses": str(setup["poses"]),
        "checkpoints": str(setup["checkpoints"]),
        "out": str(setup["base"] / "report"),
        "bootstrap": 100,
        "device": "cpu",
    }
    return RobustnessConfig.model_validate({**values, **kwargs})


@pytest.mark.slow
def test_every_source_and_control_is_scored_with_its_registration_error(setup: dict[str, Path]) -> None:
    levels = [[0.005, 0.25], [0.01, 0.5], [0.02, 1.0], [0.04, 2.0]]  # the bench profile's four (the default has two)
    summary = robustness(config(setup, pose_noise=levels))
    deltas = {v.delta: v for v in summary.variants}
    noise = [f"noise {c} cm {d} deg" for c, d in (("0.5", "0.25"), ("1", "0.5"), ("2", "1"), ("4", "2"))]
    assert set(deltas) == {"gt", "refined", "wheel", "identity", "shuffled", "plane", *noise}
    assert 0 < deltas["plane"].error_px < deltas["identity"].error_px  # the motion is right, the relief is gone
    errors = [deltas[name].error_px for name in noise]
    assert errors == sorted(errors) and errors[0] > 0  # more pose noise, farther from the ground truth's Δ
    assert deltas["refined"].trained_with == "refined" and deltas["refined"].versus_trained is None
    assert deltas["wheel"].versus_trained is not None and deltas["wheel"].versus_temporal is not None
    assert deltas["gt"].error_px == pytest.approx(0.0, abs=1e-6)  # refined = gt in these stores
    assert deltas["refined"].error_px == pytest.approx(0.0, abs=1e-6)
    assert deltas["identity"].error_px > 0.1 and deltas["shuffled"].error_px > 0.1  # the robot moved
    assert set(summary.baselines) == {"t-atte-random", "unet-random"}
    assert summary.undecidable  # one seed: nothing is decided, nothing marked
    out = Path(summary.out)
    report = json.loads((out / "registration.json").read_text())
    assert report["undecidable"] and len(report["variants"]) == 10
    text = (out / "registration.md").read_text()
    assert "Nothing is marked" in text and "**" not in text.split("Nothing is marked")[1]
    assert (out / "registration.png").stat().st_size > 10_000


@pytest.mark.slow
def test_the_controls_replace_the_shift_as_they_say(setup: dict[str, Path]) -> None:
    from data_schema.dataset import SequenceSource
    from models.trained import network_dataset

    source = SequenceSource(str(setup["raw"]), str(setup["sequences"]), str(setup["registration"]), "random", "eval")
    dataset = network_dataset(source, "st-atte", (64, 48))
    identity = RegistrationControl(dataset, "identity")
    shuffled = RegistrationControl(dataset, "shuffled", seed=3)
    for i in range(len(dataset)):
        own = dataset[i]["shift"]
        zeroed = identity[i]["shift"]
        assert torch.equal(torch.isfinite(zeroed), torch.isfinite(own))
        assert float(zeroed[torch.isfinite(zeroed)].abs().sum()) == 0.0
        other = int(shuffled.order[i])
        assert other != i and torch.equal(shuffled[i]["shift"].nan_to_num(7.0), dataset[other]["shift"].nan_to_num(7.0))
        assert torch.equal(shuffled[i]["frames"], dataset[i]["frames"])  # the frames stay the sample's own
    error, lost = shift_error(
        [identity[i]["shift"] for i in range(len(dataset))], [dataset[i]["shift"] for i in range(len(dataset))]
    )
    assert error > 0 and lost == 0.0


def test_a_shift_that_leaves_the_image_carries_nothing() -> None:
    from models.trained.controls import lands

    shift = torch.zeros(1, 4, 6, 2)
    assert bool(lands(shift).all())
    shift[..., 0] = 10.0  # everything moves 10 px right: off a 6 px wide image
    assert not bool(lands(shift).any())
    shift[0, :, :, 0] = torch.arange(6, dtype=torch.float32).neg()  # every column to column 0
    assert bool(lands(shift).all())
    shift[0, 0, 0, 1] = float("nan")
    assert not bool(lands(shift)[0, 0, 0]) and int(lands(shift).sum()) == 23
    _, lost = shift_error([shift], [torch.zeros_like(shift)])
    assert lost == pytest.approx(1 / 24)


@given(n=st.integers(2, 60), seed=st.integers(0, 10_000))
@settings(max_examples=40, deadline=None)
def test_derangement_moves_every_sample(n: int, seed: int) -> None:
    order = derangement(n, seed)
    assert sorted(order.tolist()) == list(range(n)) and not np.any(order == np.arange(n))
    assert np.array_equal(order, derangement(n, seed))


@pytest.mark.slow
def test_bad_inputs_are_refused_and_nothing_is_written(setup: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "report"
    with pytest.raises(RobustnessError, match=r"no .*registration for pose source\(s\) kiss_icp"):
        robustness(config(setup, sources=["kiss_icp"], out=str(out)))
    with pytest.raises(RobustnessError, match=r"no trained folder at .*st-gru-random-refined/seed0"):
        robustness(config(setup, experiments=["st-gru-random-refined"], out=str(out)))
    other = build_stores(tmp_path / "other", seed=5)  # other recordings: the models were not trained on them
    with pytest.raises(RobustnessError, match=r"refusing to test .*\(sequences fingerprint"):
        robustness(
            config(setup, raw=str(other["raw"]), sequences=str(other["sequences"]),
                   registration=str(other["registration"]), out=str(out))
        )  # fmt: skip
    with pytest.raises(ValueError, match="not ST experiments"):
        config(setup, experiments=["t-atte-random"])
    assert not out.exists()


@pytest.mark.slow
def test_pose_noise_that_leaves_no_valid_shift_is_reported_not_scored_as_zero(
    setup: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A noise level whose Δ carries no pixel (every one lost: invalid or off the image, see
    test_a_shift_that_leaves_the_image_carries_nothing) is named in the notes and left out of the curve, never scored
    as if the model had predicted nothing. The tiny stores' clamped samples repeat frames (Δ = 0 whatever the noise),
    so the level's loss is set here, where the test's question is what the stage does with it."""
    import importlib

    from stages.robustness.noise import NoisyPoseRegistration

    stage = importlib.import_module("stages.robustness.run")  # the package's `run` is the function

    measured, make_dataset = stage._error, stage._delta_dataset
    built: list[object] = []  # the error is measured on the pass that scores the dataset built last

    def delta_dataset(*args):  # noqa: ANN002, ANN202  # the stage's own signature
        built.append(make_dataset(*args))
        return built[-1]

    def error(config, meta, shifts, sources, references):  # noqa: ANN001, ANN202  # the stage's own signature
        dataset = built[-1]
        if isinstance(dataset, NoisyPoseRegistration) and dataset.trajectories and _huge(dataset):
            return 500.0, 1.0
        return measured(config, meta, shifts, sources, references)

    def _huge(dataset: NoisyPoseRegistration) -> bool:
        return any(abs(float(t[:, :2, 3].max())) > 50 for t in dataset.trajectories.values())

    monkeypatch.setattr(stage, "_error", error)
    monkeypatch.setattr(stage, "_delta_dataset", delta_dataset)
    summary = robustness(
        config(setup, pose_noise=[[0.01, 0.5], [200.0, 170.0]], controls=["identity"], out=str(tmp_path / "report"))
    )
    deltas = {v.delta for v in summary.variants}
    assert "noise 1 cm 0.5 deg" in deltas and "noise 20000 cm 170 deg" not in deltas
    assert any("noise 20000 cm 170 deg" in note and "not scored" in note for note in summary.warnings)
    report = json.loads((tmp_path / "report" / "registration.json").read_text())
    assert all(v["delta"] != "noise 20000 cm 170 deg" for v in report["variants"])
