"""train, evaluate, predict and the nuisance study: the summary on stdout, fitting 80
columns with whole names and values, and ``--json`` giving one JSON object on stdout (progress and notices on stderr).

Tiny: the stores of ``train_helpers`` (3 recordings of 1 s), a width-1/16 UNet at 64x48 trained for 2 batches.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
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


@pytest.mark.slow
def test_train_json_is_one_object_on_stdout(trained: tuple[Path, dict[str, Any]]) -> None:
    folder, data = trained
    assert data["command"] == "train" and data["experiment"] == "unet-random" and data["seed"] == 0
    assert data["out"] == str(folder) and Path(data["best_checkpoint"]).exists()
    assert data["best_epoch"] >= 0 and set(data["best"]) >= {"val/loss", "val/miou", "val/wiou"}
    assert data["warnings"] == []


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


def test_nuisances_summary_at_80_columns_and_json(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The nuisance study's CLI around a stand-in for its stage run (the real scoring needs the study's trainings)."""
    import stages.nuisances
    from models.trained.scoring import Estimate
    from stages.nuisances.run import NuisanceResult, NuisancesSummary

    gain = Estimate(0.185, 0.164, 0.209, 0.01, 3)
    result_glare = NuisanceResult("glare", 0.2, 0.3, 0.8)
    result_glare.differences = [
        ("st-atte-random-refined − t-atte-random", "clean→glare", "affected", gain),
        ("st-atte-random-refined − t-atte-random", "glare→glare", "all", Estimate(float("nan"), 0, 0, 0, 3)),
        ("t-atte-random − unet-random", "glare→glare", "all", gain),
    ]
    summary = NuisancesSummary(
        out="reports/field", metric="wiou", preset="field", experiments=["unet-random"], seeds=[0, 1, 2], images=150,
        recordings=3, undecidable="", clean={}, clean_differences=[("st-atte-random-refined − t-atte-random", gain)],
        results=[result_glare], warnings=["a note"],
    )  # fmt: skip
    monkeypatch.setattr(stages.nuisances, "run", lambda config, ctx: summary)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("COLUMNS", "80")
    result = invoke(["nuisances"])
    fits(
        result.stdout, ["glare", "clean→glare", "affected", "+18.5 [+16.4, +20.9]", "n/a", "reports/field/nuisances.md"]
    )
    assert "t-atte-random − unet-random" not in result.stdout  # the table is ST − T; the report has the rest
    data = json.loads(invoke(["nuisances", "--json"]).stdout)
    assert data["command"] == "nuisances" and data["out"] == "reports/field" and data["warnings"] == ["a note"]
