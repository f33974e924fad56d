"""The whole DVC pipeline at a tiny scale: every stage's wiring (cmd, deps, outs, params) works, and a
second `dvc repro` does nothing. Runs the real `croptrail` commands through `dvc repro` in a scratch
git + DVC repository holding this project's dvc.yaml and a shrunken params.yaml."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml
from dvc_helpers import BIN, init_repo, run_in

ROOT = Path(__file__).resolve().parents[1]

TINY = {
    "simulate": {"recordings": 3, "duration": 0.8, "width": 96, "height": 64, "label_every": 2},
    "sequences": {"splits": {"by": "recording", "counts": {"train": "rest", "val": 1, "eval": 1}}},
    "train": {
        "size": [64, 48],
        "steps": 2,
        "val_every_steps": 1,
        "decay_steps": 1,
        "batch_size": 2,
        "num_workers": 0,
        "cache": False,
        "seeds": [0, 1],
    },
    "evaluate": {"experiments": ["unet-random", "st-gru-random-refined"], "panels": 1, "bootstrap": 50},
    "predict": {"experiment": "st-gru-random-refined", "bootstrap": 100},
    "robustness": {"experiments": ["st-gru-random-refined"], "baselines": ["unet-random"], "bootstrap": 100},
}


def _tiny_params() -> dict:
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    for section, values in TINY.items():
        params[section] = {**params.get(section, {}), **values}
    return params


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("git") is None, reason="git is needed for a DVC repository")
def test_tiny_dvc_pipeline_runs_and_a_second_repro_does_nothing(tmp_path: Path) -> None:
    repo = tmp_path / "project"
    repo.mkdir()
    shutil.copy(ROOT / "dvc.yaml", repo / "dvc.yaml")
    (repo / "params.yaml").write_text(yaml.safe_dump(_tiny_params(), sort_keys=False))
    (repo / ".gitignore").write_text("/data/\n/reports/\n/metrics/\n/checkpoints/\n")
    init_repo(repo)
    first = run_in([str(BIN / "dvc"), "repro"], repo)
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-4000:]
    for stage in (
        "simulate@field",
        "extract@glasshouse",
        "refine@field",
        "sequences@field",
        "register@glasshouse",
        "train@field-unet-random-0",
        "train@glasshouse-st-gru-random-refined-1",
        "evaluate@field",
        "robustness@glasshouse",
        "predict@glasshouse",
    ):
        assert f"Running stage '{stage}'" in first.stdout, stage
    assert (repo / "data/field/registration.zarr").is_dir()
    meta = json.loads((repo / "checkpoints/glasshouse/st-gru-random-refined/seed1/model.json").read_text())
    assert (meta["seed"], meta["steps"]) == (1, 2)
    metrics = json.loads((repo / "metrics/evaluate/field.json").read_text())
    assert metrics["table1"]["st-gru"]["seeds"] == 2 and "delta_bl" in metrics["table1"]["st-gru"]
    assert (repo / "reports/evaluate/field/per_image.npz").exists()
    robust = json.loads((repo / "reports/robustness/field/registration.json").read_text())
    assert {v["delta"] for v in robust["variants"]} >= {"refined", "wheel", "identity", "shuffled"}
    assert robust["seeds"] == [0, 1] and robust["undecidable"]  # 2 seeds of train.seeds: nothing decided
    modes = json.loads((repo / "reports/predict/field/modes/modes.json").read_text())
    assert modes["split"] == "eval" and modes["sequence_length"] == 5 and modes["images"] > 0
    for overlay in ("overlay.mcap", "overlay.mp4"):
        assert (repo / "reports/predict/field" / overlay).stat().st_size > 0
    second = run_in([str(BIN / "dvc"), "repro"], repo)
    assert second.returncode == 0, second.stderr
    assert "Running stage" not in second.stdout, second.stdout
    status = run_in([str(BIN / "dvc"), "status"], repo)
    assert "up to date" in status.stdout.lower(), status.stdout


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("git") is None, reason="git is needed for a DVC repository")
def test_tiny_dvc_pipeline_with_every_store_on_s3(s3_bucket: str, tmp_path: Path) -> None:
    """examples/object-storage/dvc.yaml on the moto S3 server: every store at a URL, receipts tracked by DVC."""
    import fsspec

    repo = tmp_path / "project"
    repo.mkdir()
    example = ROOT / "examples" / "object-storage"
    shutil.copy(example / "dvc.yaml", repo / "dvc.yaml")
    stores = f"{s3_bucket}/croptrail"
    (repo / "stores.yaml").write_text(yaml.safe_dump({"stores": stores}))
    params = _tiny_params()
    params["train"]["seeds"] = [0]
    params["evaluate"]["experiments"] = ["unet-random", "st-gru-random-refined"]
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (repo / ".gitignore").write_text("/bags/\n/reports/\n/metrics/\n/checkpoints/\n/receipts/\n")
    init_repo(repo)
    first = run_in([str(BIN / "dvc"), "repro"], repo)
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-4000:]
    for stage in ("extract", "refine", "sequences", "register", "train@st-gru-random-refined-0", "evaluate"):
        assert f"Running stage '{stage}'" in first.stdout, stage
    assert not (repo / "data").exists()  # no store on local disk
    fs, root = fsspec.core.url_to_fs(stores)
    fs.invalidate_cache()
    assert sorted(p.rpartition("/")[2] for p in fs.ls(root, detail=False)) == [
        "poses.zarr",
        "raw.zarr",
        "registration.zarr",
        "sequences.zarr",
    ]
    receipt = json.loads((repo / "receipts/register.json").read_text())
    assert receipt["command"] == "register" and receipt["out"] == f"{stores}/registration.zarr"
    metrics = json.loads((repo / "metrics/evaluate.json").read_text())
    assert metrics["table1"]["st-gru"]["seeds"] == 1
    second = run_in([str(BIN / "dvc"), "repro"], repo)
    assert second.returncode == 0, second.stderr
    assert "Running stage" not in second.stdout, second.stdout


@pytest.mark.slow
def test_dvc_in_this_repository_sees_only_the_projects_pipeline() -> None:
    """`make run` is `dvc repro` here: DVC collects every dvc.yaml of the tree, so examples/ must be ignored
    (.dvcignore), or its object-storage pipeline, whose params live elsewhere, stops every repro."""
    done = run_in([str(BIN / "dvc"), "dag", "--md"], ROOT)  # builds the whole repository's graph, as repro does
    assert done.returncode == 0 and "ERROR" not in done.stderr, done.stderr
    assert "extract@field" in done.stdout and "examples" not in done.stdout + done.stderr
