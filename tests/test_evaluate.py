"""croptrail evaluate on tiny trained models: metrics against a hand-computed confusion matrix, the tables,
the figures, the DVC metrics file and bad inputs."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
import torch
import yaml
from torch.utils.data import DataLoader
from train_helpers import build_stores, tiny_config
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.params import stage_config
from stages.evaluate import EvaluateConfig, EvaluateError, run
from stages.train import load_trained
from stages.train import run as train
from stages.train.data import check_inputs, make_dataset
from stages.train.experiments import forward

#: Enough folders for a row of every table: Table I (UNet, T-Atte, ST-Atte), II (T-/ST-Atte), III (ST-Atte).
EXPERIMENTS = ["unet-random", "t-atte-random", "st-atte-random-refined", "t-atte-regular", "st-atte-regular-refined",
               "st-atte-random-wheel"]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("evaluate")
    stores = build_stores(base / "stores")
    for name in EXPERIMENTS:
        train(tiny_config(stores, base / "checkpoints" / name, name, epochs=1, max_train_batches=1))
    return {**stores, "checkpoints": base / "checkpoints", "base": base}


def config(setup: dict[str, Path], **kwargs: object) -> EvaluateConfig:
    values = {"experiments": EXPERIMENTS, "raw": str(setup["raw"]), "sequences": str(setup["sequences"]),
              "registration": str(setup["registration"]), "checkpoints": str(setup["checkpoints"]),
              "out": str(setup["base"] / "report"), "metrics": str(setup["base"] / "metrics" / "field.json"),
              "panels": 2, "device": "cpu"}
    values.update(kwargs)
    return EvaluateConfig.model_validate(values)


@pytest.fixture(scope="module")
def evaluated(setup: dict[str, Path]):
    return run(config(setup))


def hand_confusion(setup: dict[str, Path], name: str, spacing: str) -> np.ndarray:
    """The eval split's confusion matrix M[gt, pred], counted with numpy from the model's own predictions."""
    network, meta = load_trained(setup["checkpoints"] / name)
    train_config = tiny_config(setup, setup["base"] / "unused", meta["experiment"])
    dataset = make_dataset(check_inputs(train_config), train_config, "eval", spacing=spacing)
    k = len(meta["classes"])
    matrix = np.zeros((k, k), np.int64)
    with torch.inference_mode():
        for batch in DataLoader(dataset, batch_size=2):
            pred = forward(network, meta["model"], batch["frames"], batch.get("shift"), batch.get("target_depth")).argmax(1)
            gt, pr = batch["label"].numpy().ravel(), pred.numpy().ravel()
            keep = gt != 255
            np.add.at(matrix, (gt[keep], pr[keep]), 1)
    return matrix


def test_metrics_match_a_hand_computed_confusion_matrix(setup, evaluated) -> None:
    results = json.loads((setup["base"] / "report" / "results.json").read_text())
    for key, ev in results["evaluations"].items():
        name, spacing = key.split("@")
        matrix = hand_confusion(setup, name, spacing)
        assert np.array_equal(np.array(ev["confusion_matrix"]), matrix), key
        tp = np.diag(matrix).astype(float)
        union = matrix.sum(0) + matrix.sum(1) - tp
        iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
        w = np.array(ev["class_weights"])
        defined = ~np.isnan(iou)
        for c, value in zip(ev["classes"], iou):
            assert ev["iou"][c] == (None if math.isnan(value) else pytest.approx(100 * value, abs=0.006))
        assert ev["miou"] == pytest.approx(100 * np.nanmean(iou), abs=0.006)
        assert ev["wiou"] == pytest.approx(100 * (w * np.nan_to_num(iou))[defined].sum() / w[defined].sum(), abs=0.006)
        assert ev["samples"] == len(ev["per_image"]) == (6 if spacing == "random" else 3)


def test_tables_cells_and_metrics_file(setup, evaluated) -> None:
    tables = evaluated.tables
    assert list(tables.table1) == ["unet", "t-atte", "st-atte"]
    assert list(tables.table2) == ["t-atte", "st-atte"] and list(tables.table3) == ["st-atte"]
    reg, rnd = tables.table2["st-atte"]
    assert (reg.train_spacing, reg.test_spacing, rnd.train_spacing, rnd.test_spacing) == ("regular",) * 3 + ("random",)
    wheel, refined = tables.table3["st-atte"]
    assert (wheel.odometry, refined.odometry) == ("wheel", "refined")
    assert refined is tables.table1["st-atte"]
    metrics = json.loads((setup["base"] / "metrics" / "field.json").read_text())
    assert metrics["metric"] == "wiou"  # field preset -> wIoU (paper)
    assert metrics["table1"]["unet"]["delta_bl"] == 0.0
    assert metrics["table1"]["st-atte"]["wiou"] == pytest.approx(100 * refined.wiou, abs=0.006)
    assert metrics["table2"]["st-atte"]["delta"] == pytest.approx(100 * (rnd.wiou - reg.wiou), abs=0.02)
    assert set(metrics["table3"]["st-atte"]) == {"wheel", "refined", "delta"}
    text = (setup["base"] / "report" / "tables.md").read_text()
    for heading in ("## Table I", "## Table II", "## Table III", "## Per-class IoU"):
        assert heading in text
    assert "| ST-Atte |" in text and "paper SB20" in text and "lacks deeplabv3" in text
    assert text.count("| st-atte-regular-refined |") == 2  # tested on regular and on random


def test_figures_are_images(setup, evaluated) -> None:
    for name in ("qualitative.png", "table1.png"):
        image = mpimg.imread(setup["base"] / "report" / name)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 200, name
        assert image[..., :3].std() > 0.05, f"{name} is blank"


def test_missing_folder_wrong_preset_and_missing_split(setup, tmp_path) -> None:
    with pytest.raises(EvaluateError, match="no trained folder .*st-gru-random-refined.*croptrail train"):
        run(config(setup, experiments=[*EXPERIMENTS, "st-gru-random-refined"], out=str(tmp_path / "r")))
    assert not (tmp_path / "r").exists()
    moved = tmp_path / "checkpoints"
    shutil.copytree(setup["checkpoints"] / "unet-random", moved / "unet-random")
    meta = json.loads((moved / "unet-random" / "model.json").read_text())
    meta["preset"] = "glasshouse"
    (moved / "unet-random" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(EvaluateError, match="trained for the 'glasshouse' preset"):
        run(config(setup, experiments=["unet-random"], checkpoints=str(moved), out=str(tmp_path / "r")))
    with pytest.raises(EvaluateError, match="no split 'test'"):
        run(config(setup, experiments=["unet-random"], split="test", out=str(tmp_path / "r")))


def test_params_experiments_match_the_dvc_train_matrix() -> None:
    root = Path(__file__).resolve().parents[1]
    params = yaml.safe_load((root / "params.yaml").read_text())
    dvc = yaml.safe_load((root / "dvc.yaml").read_text())
    assert dvc["stages"]["train"]["matrix"]["experiment"] == "${evaluate.experiments}"
    assert "--experiment ${item.experiment}" in dvc["stages"]["train"]["cmd"]
    assert "--out checkpoints/${item.preset}/${item.experiment}" in " ".join(dvc["stages"]["train"]["cmd"].split())
    evaluate = stage_config("evaluate", EvaluateConfig, root / "params.yaml")
    assert evaluate.experiments == params["evaluate"]["experiments"]
    assert len(evaluate.experiments) == 12


def test_cli_evaluate(setup, tmp_path) -> None:
    result = CliRunner().invoke(app, [
        "evaluate", "--experiments", "unet-random,st-atte-random-refined", "--raw", str(setup["raw"]),
        "--sequences", str(setup["sequences"]), "--registration", str(setup["registration"]),
        "--checkpoints", str(setup["checkpoints"]), "--out", str(tmp_path / "report"),
        "--metrics", str(tmp_path / "m.json"), "--device", "cpu", "--panels", "1",
    ])
    assert result.exit_code == 0, result.output
    assert "Table I" in result.output and (tmp_path / "report" / "tables.md").exists()
    assert json.loads((tmp_path / "m.json").read_text())["table1"]["st-atte"]["wiou"] is not None


def test_paper_params_validate_and_copy_the_other_sections() -> None:
    from pipeline.params import SECTIONS, read_params, section_model

    root = Path(__file__).resolve().parents[1]
    paper, _ = read_params(root / "params-paper.yaml")
    default, _ = read_params(root / "params.yaml")
    assert set(paper) == set(default)
    for section in paper:
        assert section in SECTIONS
        stage_config(section, section_model(section), root / "params-paper.yaml")  # every section validates
    for section in set(paper) - {"simulate", "train", "evaluate"}:
        assert paper[section] == default[section], (
            f"params-paper.yaml's {section!r} section differs from params.yaml's: copy it over (only simulate, train "
            "and evaluate are paper-specific)")
    train = stage_config("train", section_model("train"), root / "params-paper.yaml")
    assert (train.width, train.size, train.epochs, train.val_every) == (1.0, (640, 480), 500, 5)
    assert paper["evaluate"]["experiments"] == default["evaluate"]["experiments"]
