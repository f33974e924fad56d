"""Issue 17 items 1 and 7 for train, evaluate, predict and study: the summary on stdout, fitting 80 columns with
whole names and values, and ``--json`` giving one JSON object on stdout (progress and notices on stderr).

Tiny: the stores of ``train_helpers`` (3 recordings of 1 s), a width-1/16 UNet at 64x48 trained for 2 batches.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from train_helpers import build_stores
from typer.testing import CliRunner

from pipeline.cli import app


def fits(out: str, words: list[str], width: int = 80) -> None:
    """Every line within ``width`` columns (warnings included: ``Summary.emit`` wraps them at spaces), and each of
    ``words`` whole on one line somewhere."""
    assert out.strip(), "nothing on stdout"
    assert max(len(line) for line in out.splitlines()) <= width, out
    for word in words:
        assert re.search(rf"(?<![\w/.-]){re.escape(word)}(?![\w/-])", out), (word, out)


def invoke(args: list[str]) -> Any:
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return build_stores(tmp_path_factory.mktemp("summaries"))


def train_args(stores: dict[str, Path], out: Path | str) -> list[str]:
    return [
        "train",
        "--experiment",
        "unet-random",
        "--raw",
        str(stores["raw"]),
        "--sequences",
        str(stores["sequences"]),
        "--out",
        str(out),
        "--size",
        "64x48",
        "--width",
        "0.0625",
        "--epochs",
        "1",
        "--max-train-batches",
        "2",
        "--threads",
        "1",
        "--no-progress",
    ]


@pytest.fixture(scope="module")
def trained(stores: dict[str, Path]) -> tuple[Path, dict[str, Any]]:
    """A trained folder in evaluate's layout (<checkpoints>/<experiment>/seed0), by ``train --json``."""
    folder = stores["raw"].parent / "checkpoints" / "unet-random" / "seed0"
    result = invoke([*train_args(stores, folder), "--json"])
    return folder, json.loads(result.stdout)


def test_train_json_is_one_object_on_stdout(trained: tuple[Path, dict[str, Any]]) -> None:
    folder, data = trained
    assert data["command"] == "train" and data["experiment"] == "unet-random" and data["seed"] == 0
    assert data["out"] == str(folder) and Path(data["best_checkpoint"]).exists()
    assert data["best_epoch"] >= 0 and set(data["best"]) >= {"val/loss", "val/miou", "val/wiou"}
    assert data["warnings"] == []


def test_train_summary_at_80_columns(stores: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("COLUMNS", "80")
    result = invoke(train_args(stores, "checkpoints/field/unet-random/seed0"))
    fits(result.stdout, ["unet-random", "checkpoints/field/unet-random/seed0", "val mIoU", "crop", "weed"])
    assert "best checkpoint (by val/wiou): checkpoints/field/unet-random/seed0/best.ckpt" in result.stdout
    assert "trained unet-random" not in result.stderr  # the summary is on stdout only; progress on stderr
    assert "training unet-random seed 0" in result.stderr


def evaluate_args(stores: dict[str, Path], folder: Path, out: str) -> list[str]:
    return [
        "evaluate",
        "--experiments",
        "unet-random",
        "--seeds",
        "0",
        "--raw",
        str(stores["raw"]),
        "--sequences",
        str(stores["sequences"]),
        "--checkpoints",
        str(folder.parent.parent),
        "--out",
        f"{out}/report",
        "--metrics",
        f"{out}/metrics.json",
        "--device",
        "cpu",
        "--panels",
        "0",
        "--bootstrap",
        "20",
    ]


def test_evaluate_summary_at_80_columns_and_json(stores, trained, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    folder, _ = trained
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("COLUMNS", "80")
    result = invoke(evaluate_args(stores, folder, "reports/evaluate/field"))
    reports = ["reports/evaluate/field/report/tables.md", "reports/evaluate/field/metrics.json"]
    fits(result.stdout, ["unet", "wIoU", *reports])
    assert "Table I" in result.stdout and "Table I" not in result.stderr
    data = json.loads(invoke([*evaluate_args(stores, folder, "again"), "--json"]).stdout)
    assert data["command"] == "evaluate" and data["evaluations"] == ["unet-random/seed0@random"]
    assert data["table1"]["unet"]["seeds"] == 1 and data["table1"]["unet"]["mean"] is not None
    assert data["tables_md"] == "again/report/tables.md" and Path(data["tables_md"]).exists()
    assert any("lacks" in w for w in data["warnings"])  # Table I has UNet only: the stage's note is kept


def test_predict_summary_at_80_columns_and_json(stores, trained, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    folder, _ = trained
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("COLUMNS", "80")
    args = ["predict", "--model", str(folder), "--raw", str(stores["raw"]), "--device", "cpu"]
    result = invoke([*args, "--out", "p.zarr"])
    names = [f"field_0000_00{k}" for k in range(3)]
    fits(result.stdout, [*names, "frames/s", "p.zarr"])
    assert "frames/s" not in result.stderr
    data = json.loads(invoke([*args, "--out", "q.zarr", "--json"]).stdout)
    assert data["command"] == "predict" and data["out"] == "q.zarr" and data["pose_source"] is None
    assert [r["name"] for r in data["recordings"]] == names
    assert data["frames"] == sum(r["frames"] for r in data["recordings"]) > 0 and data["comparison"] is None


def study_results() -> dict[str, Any]:
    """The shape of mechanism.json's results, with made-up numbers (what the study CLI prints from)."""
    displays = {
        "unet": "UNet (still image)",
        "t-atte": "T-Atte",
        "st-atte": "ST-Atte",
        "st-atte-identity": "ST-Atte, Δ = I (ablation, trained and tested)",
        "st-atte@identity": "ST-Atte trained with Δ, tested with Δ = I",
    }
    region = {"pixels": 10, "wiou": 0.25, "wiou_interval": [0.2, 0.3], "miou": 0.5, "miou_interval": [0.4, 0.6]}
    gain = {"wiou": {"difference": 0.185, "interval": [0.164, 0.209]}}
    return {
        "preset": "field",
        "metric": "wiou",
        "eval_images": 111,
        "rows": {k: {"display": v, "affected": region, "overall": region} for k, v in displays.items()},
        "differences": {"st-atte - t-atte": {"affected": gain}},
        "verdict": {"target_met": True},
        "config": {"not": "in the --json summary"},
    }


def test_study_summary_at_80_columns_and_json(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The study's CLI around a stand-in for its stage run (the real study takes minutes)."""
    import stages.study

    summary = SimpleNamespace(
        report="reports/study/field",
        results=study_results(),
        seconds=816.0,
        step_seconds={"simulate": 60.0},
        warnings=["a note"],
    )
    monkeypatch.setattr(stages.study, "run", lambda config, ctx: summary)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("COLUMNS", "80")
    result = invoke(["study", "--workers", "1"])
    keys = list(summary.results["rows"])
    fits(result.stdout, [*keys, "25.0 [20.0, 30.0]", "+18.5", "reports/study/field/mechanism.md", "(ablation,"])
    assert "ST-Atte, Δ = I (ablation, trained and tested)" in result.stdout  # the long names, one per line
    data = json.loads(invoke(["study", "--workers", "1", "--json"]).stdout)
    assert data["command"] == "study" and list(data["rows"]) == keys and data["verdict"]["target_met"] is True
    assert data["warnings"] == ["a note"] and "config" not in data
