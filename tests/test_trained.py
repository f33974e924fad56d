"""The public trained-model API (``models.trained``): model identity, reading and loading a trained folder with its
checks, the input checks, and that the stages using a trained model depend on it rather than on train's modules.

Folders are made by hand (a tiny network's weights saved the way Lightning saves them), so the file runs in seconds
without a training.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from data_schema.errors import CroptrailError
from models.errors import ModelError
from models.recurrent import MODEL_NAMES
from models.trained import (
    DISPLAY,
    FORMAT,
    CachedDataset,
    ToNetworkSize,
    TrainedModelError,
    build_network,
    check_classes,
    check_input_size,
    check_seeds,
    forward,
    is_registered,
    is_still,
    load_trained,
    read_meta,
    seed_folder,
)

ROOT = Path(__file__).resolve().parents[1]
HPARAMS = {"model_name": "st-atte", "num_classes": 3, "preset": "field", "width": 1 / 16}


def write_folder(folder: Path, hparams: dict[str, Any] = HPARAMS, *, weights: dict[str, Any] | None = None) -> None:
    """A finished training folder: model.json and a best.ckpt holding ``model.*`` weights like Lightning's."""
    folder.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    if weights is None:
        weights = {f"model.{k}": v for k, v in build_network(hparams).state_dict().items()}
    state = weights
    torch.save({"state_dict": state}, folder / "best.ckpt")
    meta = {"format": FORMAT, "model": hparams["model_name"], "hparams": hparams, "classes": ["a", "b", "c"]}
    (folder / "model.json").write_text(json.dumps(meta))


# ----------------------------------------------------------------------------------------------- identity
def test_identity_of_the_six_models() -> None:
    assert set(DISPLAY) == set(MODEL_NAMES)
    assert [m for m in MODEL_NAMES if is_still(m)] == ["unet", "deeplabv3"]
    assert [m for m in MODEL_NAMES if is_registered(m)] == ["st-gru", "st-atte"]
    assert not any(is_still(m) and is_registered(m) for m in MODEL_NAMES)


def test_forward_feeds_each_kind_what_it_takes() -> None:
    torch.manual_seed(0)
    frames = torch.rand(1, 3, 3, 32, 32)
    still = build_network({**HPARAMS, "model_name": "unet"}).eval()
    with torch.inference_mode():
        assert torch.equal(forward(still, "unet", frames), still(frames[:, -1]))  # the last frame only
    st = build_network(HPARAMS).eval()
    with pytest.raises(TrainedModelError, match="st-atte needs the registration"):
        forward(st, "st-atte", frames)
    shift, depth = torch.zeros(1, 2, 32, 32, 2), torch.ones(1, 2, 32, 32)
    with torch.inference_mode():
        assert forward(st, "st-atte", frames, shift, depth).shape == (1, 3, 32, 32)


# ------------------------------------------------------------------------------------------------ folders
def test_a_folder_round_trips_without_lightning(tmp_path: Path) -> None:
    write_folder(tmp_path / "m")
    network, meta = load_trained(tmp_path / "m")
    assert not network.training and meta["model"] == "st-atte"
    torch.manual_seed(0)
    expected = build_network(HPARAMS).state_dict()
    assert all(torch.equal(v, expected[k]) for k, v in network.state_dict().items())


def test_a_folder_without_model_json_says_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(TrainedModelError, match=r"no trained model \(model.json is missing\).*croptrail train --out"):
        read_meta(tmp_path)
    (tmp_path / "last.ckpt").write_bytes(b"")
    with pytest.raises(TrainedModelError, match="did not finish.*--resume"):
        read_meta(tmp_path)


def test_a_damaged_or_foreign_model_json(tmp_path: Path) -> None:
    (tmp_path / "model.json").write_text("{not json")
    with pytest.raises(TrainedModelError, match="not valid JSON"):
        read_meta(tmp_path)
    (tmp_path / "model.json").write_text(json.dumps({"format": 99}))
    with pytest.raises(TrainedModelError, match="model format 99; this croptrail reads format 1"):
        read_meta(tmp_path)


def test_foreign_damaged_missing_and_mismatched_checkpoints(tmp_path: Path) -> None:
    write_folder(tmp_path / "foreign", weights={"encoder.weight": torch.zeros(1)})
    with pytest.raises(TrainedModelError, match="no network weights.*not a croptrail checkpoint"):
        load_trained(tmp_path / "foreign")
    write_folder(tmp_path / "damaged")
    (tmp_path / "damaged" / "best.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(TrainedModelError, match=r"(?s)cannot be read.*re-run the training"):
        load_trained(tmp_path / "damaged")
    (tmp_path / "damaged" / "best.ckpt").unlink()
    with pytest.raises(TrainedModelError, match="best.ckpt is missing"):
        load_trained(tmp_path / "damaged")
    write_folder(tmp_path / "mixed")
    unet = {f"model.{k}": v for k, v in build_network({**HPARAMS, "model_name": "unet"}).state_dict().items()}
    torch.save({"state_dict": unet}, tmp_path / "mixed" / "best.ckpt")
    with pytest.raises(TrainedModelError, match="does not fit the network model.json describes.*mixes two trainings"):
        load_trained(tmp_path / "mixed")


def test_the_error_is_a_croptrail_error() -> None:
    assert issubclass(TrainedModelError, CroptrailError)  # the CLI prints it as one paragraph


def test_seed_folders_and_seed_lists() -> None:
    assert seed_folder(3) == "seed3"
    assert check_seeds([0, 1, 2], "x") == [0, 1, 2]
    for bad, message in (([], "is empty"), ([1, 1], r"seed\(s\) \[1\] more than once"), ([-1], "negative")):
        with pytest.raises(ValueError, match=message):
            check_seeds(bad, "train.seeds")


# ------------------------------------------------------------------------------------------------- inputs
@pytest.mark.parametrize("model", ["unet", "st-atte"])
def test_input_size_check_names_the_sizes_that_work(model: str) -> None:
    network = build_network({**HPARAMS, "model_name": model})
    check_input_size(network, 48, 64)
    with pytest.raises(ModelError, match="multiples of 16"):
        check_input_size(network, 96, 100)


def test_class_check(tmp_path: Path) -> None:
    meta = {"classes": ["background", "crop", "weed"]}
    check_classes(tmp_path, meta, [["background", "crop", "weed"], ["background", "plant"]], "raw.zarr")
    with pytest.raises(TrainedModelError, match=r"predicts classes .*crop.*but raw.zarr labels.*another data set"):
        check_classes(tmp_path, meta, [["background", "plant"]], "raw.zarr")


def test_to_network_size_resizes_shifts_only() -> None:
    item = {"shift": torch.full((2, 96, 128, 2), 4.0), "target_depth": torch.ones(2, 96, 128)}
    out = ToNetworkSize((64, 48))(item)
    assert out["shift"].shape == (2, 48, 64, 2) and out["target_depth"].shape == (2, 48, 64)
    assert torch.allclose(out["shift"], torch.full_like(out["shift"], 2.0))  # scaled by w/W, h/H (paper Eq. 4)
    still = {"frames": torch.zeros(1, 3, 48, 64)}
    assert ToNetworkSize((64, 48))(still) is still


def test_cached_dataset_reads_each_item_once() -> None:
    reads: list[int] = []

    class Counting:
        def __len__(self) -> int:
            return 3

        def __getitem__(self, index: int) -> dict[str, Any]:
            reads.append(index)
            return {"index": index}

    cached = CachedDataset(Counting())
    assert len(cached) == 3
    assert [cached[i]["index"] for i in (0, 1, 0, 1, 2)] == [0, 1, 0, 1, 2]
    assert reads == [0, 1, 2]


# ------------------------------------------------------------------------------------------------ layering
@pytest.mark.slow
def test_the_api_imports_neither_stages_nor_pipeline_nor_lightning() -> None:
    code = (
        "import sys, models.trained; "
        "print(sorted({m.split('.')[0] for m in sys.modules "
        "if m.split('.')[0] in ('stages', 'pipeline', 'lightning')}))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def _imported_modules(folder: Path) -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for path in sorted(folder.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                found.setdefault(path.name, set()).add(node.module)
            elif isinstance(node, ast.Import):
                found.setdefault(path.name, set()).update(a.name for a in node.names)
    return found


@pytest.mark.parametrize("stage", ["evaluate", "robustness", "nuisances"])
def test_the_stages_that_score_models_use_other_stages_only_through_their_packages(stage: str) -> None:
    bad = {
        f"{name}: {module}"
        for name, modules in _imported_modules(ROOT / "stages" / stage).items()
        for module in modules
        if module.startswith("stages.") and not module.startswith(f"stages.{stage}") and module.count(".") > 1
    }
    assert not bad, f"stages/{stage} imports other stages' modules: {sorted(bad)}"
