"""croptrail study: its config, the identity registration of the ablation, the paired bootstrap, the bad input
"a model file is missing" (clear error, nothing written), and the whole study at a tiny size."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from conftest import write_registration
from typer.testing import CliRunner

from data_schema import open_store
from data_schema.registration import read_pairs
from models.metrics import iou_per_class, weighted_iou
from stages.study import ARMS, StudyConfig, StudyError, check_models, run, write_identity_registration
from stages.study.measure import bootstrap_counts, confusion, interval, scores

TINY = {
    "splits": {"train": 1, "val": 1, "eval": 1},
    "simulate": {"recordings": 3, "duration": 2.0, "width": 96, "height": 64, "label_every": 2},
    "train": {"size": [64, 48], "epochs": 1, "batch_size": 2},
    "bootstrap": 200,
}


def _config(tmp_path: Path, **values: object) -> StudyConfig:
    return StudyConfig.model_validate({"data": str(tmp_path / "data"), "report": str(tmp_path / "report"), **values})


# ------------------------------------------------------------------------------------------------ config


def test_defaults_are_valid_and_simulate_glare_on_labelled_frames_only(tmp_path: Path) -> None:
    config = _config(tmp_path)
    sim = config.simulate_config()
    assert sim.colour.labelled_glare > 0 and sim.colour.glare_probability == 0
    assert sim.recordings == config.splits.total
    assert sim.out == str(tmp_path / "data" / "bags")
    seq = config.sequences_config(["a", "b", "c", "d", "e", "f"])
    assert seq.splits.lists == {"train": ["a", "b", "c"], "val": ["d"], "eval": ["e", "f"]}
    trains = {arm: config.train_config(arm) for arm in ARMS}
    assert trains["st-atte"].registration.endswith("registration.zarr")
    assert trains["st-atte-identity"].registration.endswith("registration-identity.zarr")
    assert {c.seed for c in trains.values()} == {0} and len({c.size for c in trains.values()}) == 1
    assert {c.epochs for c in trains.values()} == {trains["unet"].epochs}  # one budget for all four


def test_params_yaml_study_section_is_valid() -> None:
    params = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())
    config = StudyConfig.model_validate(params["study"])
    assert config.presets == []  # not part of the default `dvc repro`


@pytest.mark.parametrize(
    "values, words",
    [
        ({"simulate": {"out": "x"}}, ["study.simulate cannot set out"]),
        ({"train": {"registration": "x"}}, ["study.train cannot set registration"]),
        ({"simulate": {"recordings": 5}}, ["splits 6 recordings", "simulates 5"]),
        ({"simulate": {"colour": {"labeled_glare": 1.0}}}, ["study.simulate.colour.labeled_glare"]),
        ({"train": {"size": [100, 96]}}, ["study.train.size"]),
    ],
)
def test_bad_study_params_are_one_clear_error(tmp_path: Path, values: dict, words: list[str]) -> None:
    with pytest.raises(ValueError) as info:
        _config(tmp_path, **values)
    for word in words:
        assert word in str(info.value)


# --------------------------------------------------------------------------------- identity registration


def test_identity_registration_keeps_the_samples_and_zeroes_every_shift(tmp_path: Path) -> None:
    config = _config(tmp_path)
    write_registration(Path(config.path("registration")))
    out = write_identity_registration(config)
    real, ident = open_store(config.path("registration"), "registration"), open_store(out, "registration")
    assert set(ident.groups) == set(real.groups)
    for name, group in ident.groups.items():
        assert np.array_equal(group["frames"][:], real.groups[name]["frames"][:])
        shift, depth = read_pairs(group, slice(None))
        assert shift.shape == read_pairs(real.groups[name], slice(None))[0].shape
        assert not np.isnan(shift).any() and (shift == 0).all()
    assert ident.root.attrs["identity"] is True
    assert ident.provenance["identity"]["from"] == real.path


# ---------------------------------------------------------------------------------------- measurement


def test_scores_match_models_metrics_and_bootstrap_is_paired() -> None:
    rng = np.random.default_rng(0)
    mats = rng.integers(0, 50, size=(10, 3, 3))
    weights = np.array([1.4, 18.1, 9.7])
    got = scores(mats.sum(0), weights)
    want = weighted_iou(torch.as_tensor(mats.sum(0)), torch.as_tensor(weights))
    assert np.isclose(got["wiou"], float(want))
    assert np.isclose(got["miou"], float(torch.nanmean(iou_per_class(torch.as_tensor(mats.sum(0))))))
    counts = bootstrap_counts(10, 300, seed=0)
    assert counts.shape == (300, 10) and (counts.sum(1) == 10).all()
    assert np.array_equal(counts, bootstrap_counts(10, 300, seed=0))  # fixed seed
    same = scores(np.einsum("bn,nij->bij", counts, mats), weights)["wiou"]
    assert interval(same - same, 0.95) == [0.0, 0.0]  # paired: a model against itself differs by exactly 0


def test_confusion_ignores_unlabelled_pixels() -> None:
    label = np.array([[0, 1, 255], [2, 2, 1]])
    pred = np.array([[0, 2, 1], [2, 0, 1]])
    m = confusion(pred, label, 3)
    assert m.sum() == 5 and m[0, 0] == 1 and m[1, 2] == 1 and m[2, 2] == 1 and m[2, 0] == 1 and m[1, 1] == 1


# ------------------------------------------------------------------------------------------ bad input


def _fake_models(config: StudyConfig, missing: tuple[str, str]) -> None:
    for arm, (model, _) in ARMS.items():
        folder = config.model_dir(arm)
        folder.mkdir(parents=True)
        (folder / "model.json").write_text(json.dumps({"format": 1, "model": model}))
        (folder / "best.ckpt").write_bytes(b"")
    (config.model_dir(missing[0]) / missing[1]).unlink()


@pytest.mark.parametrize(
    "missing", [("st-atte-identity", "best.ckpt"), ("st-atte-identity", "model.json"), ("unet", "best.ckpt")]
)
def test_a_missing_model_file_is_one_clear_error_and_nothing_is_written(
    tmp_path: Path, missing: tuple[str, str]
) -> None:
    config = _config(tmp_path, start_at="evaluate")
    _fake_models(config, missing)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    with pytest.raises(StudyError) as info:
        run(config)
    message = str(info.value)
    assert str(config.model_dir(missing[0]) / missing[1]) in message
    assert "--start-at train" in message and "nothing was written" in message
    if missing[0] == "st-atte-identity":
        assert "ablation" in message
    assert "\n" not in message
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    assert not config.report_dir.exists()


def test_the_cli_reports_a_missing_ablation_model_and_exits_2(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from pipeline.cli import app

    config = _config(tmp_path, start_at="evaluate")
    _fake_models(config, ("st-atte-identity", "best.ckpt"))
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"study": {"data": config.data, "report": config.report}}))
    monkeypatch.setenv("COLUMNS", "200")
    result = CliRunner().invoke(app, ["study", "--params", str(params), "--start-at", "evaluate"])
    assert result.exit_code == 2, result.output
    assert "st-atte-identity" in result.output and "best.ckpt" in result.output and "Traceback" not in result.output
    assert not config.report_dir.exists()


def test_check_models_accepts_complete_folders(tmp_path: Path) -> None:
    config = _config(tmp_path)
    _fake_models(config, ("unet", "best.ckpt"))
    (config.model_dir("unet") / "best.ckpt").write_bytes(b"")
    assert set(check_models(config)) == set(ARMS)


# ---------------------------------------------------------------------------------------- end to end


def test_the_whole_study_at_a_tiny_size(tmp_path: Path) -> None:
    """~30 s: simulate -> ... -> four trainings -> table, JSON and PNG (numbers meaningless at this size)."""
    config = _config(tmp_path, **TINY)
    summary = run(config)
    report = config.report_dir
    assert sorted(p.name for p in report.iterdir()) == ["mechanism.json", "mechanism.md", "mechanism.png"]
    results = json.loads((report / "mechanism.json").read_text())
    assert set(results["rows"]) == {"unet", "t-atte", "st-atte", "st-atte-identity", "st-atte@identity"}
    for row in results["rows"].values():
        for region in ("affected", "overall"):
            lo, hi = row[region][f"{results['metric']}_interval"]
            assert lo <= row[region][results["metric"]] <= hi
    assert results["diagnostics"]["images_with_affected_pixels"] > 0
    assert results["diagnostics"]["ablation_predictions_identical_to_t_atte"] > 0.99
    text = (report / "mechanism.md").read_text()
    assert "affected" in text and "ST-Atte" in text and "st-atte - t-atte" in text
    assert summary.results["eval_images"] == results["eval_images"]
