"""The raw store carries its setup: extract records the preset, and train, evaluate, refine,
sequences and register given a glasshouse store by path use the glasshouse setup without being told; a --preset
that contradicts the store is refused, naming both, before anything is written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from train_helpers import build_stores, tiny_config
from typer.testing import CliRunner

from data_schema.raw import RawStore
from pipeline.cli import app
from stages.runtime import PresetMismatchError
from stages.train import run as train


@pytest.fixture(scope="module")
def glass(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return build_stores(tmp_path_factory.mktemp("glass"), preset="glasshouse")


def invoke(*args: str) -> object:
    return CliRunner().invoke(app, list(args))


@pytest.mark.slow
def test_extract_records_the_preset(glass: dict[str, Path]) -> None:
    setup = RawStore.open(glass["raw"]).setup
    assert (setup.preset, setup.source) == ("glasshouse", "simulator manifest")


@pytest.mark.slow
def test_train_and_evaluate_take_the_stores_preset(glass: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "ckpt" / "unet-random" / "seed0"
    args = ["--raw", str(glass["raw"]), "--sequences", str(glass["sequences"])]
    tiny = ["--size", "64x48", "--width", "0.0625", "--epochs", "1", "--max-train-batches", "2", "--threads", "1"]
    result = invoke("train", "--experiment", "unet-random", *args, "--out", str(out), *tiny, "--no-progress")
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "model.json").read_text())
    assert meta["preset"] == "glasshouse"  # fusion levels and metric of BUP20, not the default field
    assert meta["config"]["monitor"] == "auto" and "val/miou" in json.dumps(meta["best"])
    report = tmp_path / "report"
    result = invoke(
        "evaluate", *args, "--checkpoints", str(tmp_path / "ckpt"), "--experiments", "unet-random", "--seeds", "0",
        "--out", str(report), "--metrics", str(tmp_path / "m.json"), "--panels", "0", "--json",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["preset"] == "glasshouse" and json.loads(result.stdout)["metric"] == "miou"


def test_a_contradicting_preset_is_refused(glass: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "field-on-glass"
    result = invoke(
        "train", "--preset", "field", "--experiment", "unet-random", "--raw", str(glass["raw"]),
        "--sequences", str(glass["sequences"]), "--out", str(out),
    )  # fmt: skip
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "--preset is 'field'" in text and "holds 'glasshouse' data" in text
    assert str(glass["raw"]) in text and not out.exists()
    # the library call meets the same guard (the CLI resolves the preset first; a caller may not)
    with pytest.raises(PresetMismatchError, match=r"'field' setup.*holds 'glasshouse' data.*--preset glasshouse"):
        train(tiny_config(glass, tmp_path / "lib", experiment="unet-random", preset="field"))
    assert not (tmp_path / "lib").exists()


def test_sequences_puts_its_default_output_under_the_stores_preset(
    glass: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    result = invoke("sequences", "--raw", str(glass["raw"]), "--splits", "train=rest,val=1,eval=1", "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["out"] == "data/glasshouse/sequences.zarr"
    wrong = invoke("sequences", "--raw", str(glass["raw"]), "--preset", "field")
    assert wrong.exit_code == 2 and "holds 'glasshouse' data" in " ".join(wrong.output.split())


@pytest.mark.slow
def test_refine_reports_under_the_stores_preset(
    glass: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    result = invoke("refine", "--raw", str(glass["raw"]), "--out", str(tmp_path / "poses.zarr"), "--no-kiss-icp")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "reports" / "refine" / "glasshouse").is_dir()
    assert not (tmp_path / "reports" / "refine" / "field").exists()


@pytest.mark.slow
def test_predict_takes_the_stores_preset_and_refuses_a_model_of_the_other(
    glass: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """predict --raw without --model looks for the pipeline's model of the store's preset; a model whose model.json
    records the other preset is refused with both named, and nothing is written."""
    model = tmp_path / "model"
    tiny = ["--size", "64x48", "--width", "0.0625", "--epochs", "1", "--max-train-batches", "2", "--threads", "1"]
    trained = invoke(
        "train", "--experiment", "unet-random", "--raw", str(glass["raw"]), "--sequences", str(glass["sequences"]),
        "--out", str(model), *tiny, "--no-progress",
    )  # fmt: skip
    assert trained.exit_code == 0, trained.output
    meta = json.loads((model / "model.json").read_text())
    (model / "model.json").write_text(json.dumps({**meta, "preset": "field"}))  # as a field training records it
    out = tmp_path / "pred.zarr"
    refused = invoke("predict", "--model", str(model), "--raw", str(glass["raw"]), "--out", str(out))
    text = " ".join(refused.output.split())
    assert refused.exit_code != 0 and "trained on 'field' data" in text and "holds 'glasshouse' data" in text
    assert "Traceback" not in text and not out.exists()
    monkeypatch.chdir(tmp_path)  # no checkpoints/ here: the error names the folder predict looked for
    default = invoke("predict", "--raw", str(glass["raw"]), "--out", str(out))
    assert default.exit_code != 0 and "checkpoints/glasshouse/st-atte-random-refined/seed0" in default.output
    assert not out.exists()


def test_a_store_of_neither_preset_asks_for_a_choice(glass: dict[str, Path], tmp_path: Path) -> None:
    """extract recorded no preset (classes of neither): train and evaluate given it by path refuse to guess field,
    naming the store and the two ways to choose; nothing is written."""
    import shutil

    import zarr

    raw = tmp_path / "raw.zarr"
    shutil.copytree(glass["raw"], raw)
    zarr.open_group(str(raw), mode="r+").attrs["setup"] = {"preset": None, "source": "none"}
    out = tmp_path / "ckpt" / "unet-random" / "seed0"
    args = ["--raw", str(raw), "--sequences", str(glass["sequences"])]
    result = invoke("train", "--experiment", "unet-random", *args, "--out", str(out))
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and f"{raw} records no preset" in text, result.output
    assert "--preset field or --preset glasshouse" in text and "train.levels and train.monitor" in text
    assert not out.exists()
    result = invoke("evaluate", *args, "--checkpoints", str(tmp_path / "ckpt"), "--out", str(tmp_path / "report"))
    assert result.exit_code == 2 and "records no preset" in result.output and not (tmp_path / "report").exists()
