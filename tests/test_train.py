"""croptrail train: a tiny end-to-end run, reloading, the dataset in workers, resuming, and bad inputs.

Everything trains at width 1/16 on 64x48 inputs for 1-2 epochs of at most 2 batches (see ``train_helpers``).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import get_args

import numpy as np
import pytest
import torch
import zarr
from torch.utils.data import DataLoader
from train_helpers import SIZE, build_stores, tiny_config
from typer.testing import CliRunner

from data_schema.errors import CroptrailError, StoreError
from data_schema.spec import POSE_SOURCES
from data_schema.store import forget_opened, validation_count
from models.trained import forward, load_trained
from pipeline.cli import app
from pipeline.params import ParamsError, stage_config
from stages.sequences import SequencesConfig
from stages.sequences import run as sequences
from stages.train import Experiment, TrainConfig, TrainError, parse_experiment, run
from stages.train.config import PoseSource
from stages.train.data import check_inputs, make_dataset
from stages.train.module import SegmentationTask


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: on 2 shared cores OpenMP's spinning threads slow tiny kernels down."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return build_stores(tmp_path_factory.mktemp("train-stores"))


@pytest.fixture(scope="module")
def trained(stores: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("trained") / "st-atte"
    return out, run(tiny_config(stores, out, epochs=2))


# ------------------------------------------------------------------------------------------- experiments
@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("st-atte-random-wheel", Experiment("st-atte", "random", "wheel")),
        ("st-gru-random", Experiment("st-gru", "random", "refined")),
        ("t-gru-regular", Experiment("t-gru", "regular")),
        ("unet-my-spacing", Experiment("unet", "my-spacing")),
        ("st-atte-my-spacing-kiss_icp", Experiment("st-atte", "my-spacing", "kiss_icp")),
    ],
)
def test_experiment_names(name: str, expected: Experiment) -> None:
    assert parse_experiment(name) == expected
    assert parse_experiment(expected.name) == expected


def test_the_config_names_the_pose_sources_of_the_contract() -> None:
    assert get_args(PoseSource) == POSE_SOURCES


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("resnet-random", "does not start with a model name"),
        ("unet-random-wheel", "takes no odometry"),
        ("st-atte-", "needs a spacing"),
        # the diagnosis names the part that is wrong
        ("st-atte-random-refind", r"the odometry 'refind' is unknown \(did you mean 'refined', st-atte-random-refined"),
        ("st-atte", r"names a model but no spacing mode: write st-atte-<spacing>-<odometry>, e.g. st-atte-random-ref"),
        ("t-gru", r"no spacing mode: write t-gru-<spacing>, e.g. t-gru-random$"),
        ("foo-random", r"'foo' is not a model name; the models are unet, "),
        ("st-aten-random", r"'st-aten' is not a model name \(did you mean 'st-atte'\?\)"),
    ],
)
def test_bad_experiment_names(name: str, message: str) -> None:
    with pytest.raises(TrainError, match=message):
        parse_experiment(name)


# -------------------------------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_training_writes_checkpoints_model_json_and_dvclive(trained: tuple[Path, object]) -> None:
    out, summary = trained
    for name in ("best.ckpt", "last.ckpt", "model.json", "dvclive/metrics.json", "dvclive/plots/images/curves.png"):
        assert (out / name).exists(), name
    meta = json.loads((out / "model.json").read_text())
    assert meta["model"] == "st-atte" and meta["preset"] == "field" and meta["spacing"] == "random"
    assert meta["odometry"] == "refined" and meta["uses_registration"] and meta["size"] == list(SIZE)
    assert meta["classes"] == ["background", "crop", "weed"]
    f = np.array(meta["class_frequencies"])
    assert f.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(meta["class_weights"], 1 / np.log(1.02 + f))  # paper Eq. 9
    counts = np.array(meta["class_pixels"])
    np.testing.assert_allclose(f, counts / counts.sum())
    assert meta["monitor"] == "val/wiou"  # field -> wIoU (paper)
    assert meta["epochs_run"] == 2 and len(meta["history"]) == 2
    assert meta["steps"] == summary.steps == 2 * 2  # 2 epochs of max_train_batches=2
    assert meta["seed"] == 0 and meta["name"] == "st-atte-random-refined"
    best = max(meta["history"], key=lambda e: e["metrics"]["val/wiou"])
    assert meta["best"]["epoch"] == best["epoch"] == summary.best_epoch
    metrics = json.loads((out / "dvclive/metrics.json").read_text())
    assert {"loss", "miou", "wiou", "iou"} <= set(metrics["val"]) and "loss" in metrics["train"]
    assert (out / "dvclive/plots/metrics/val/wiou.tsv").read_text().count("\n") == 3  # header + 2 validations


def test_reloaded_model_predicts_exactly_like_the_checkpoint(trained: tuple[Path, object], stores) -> None:
    out, _ = trained
    network, meta = load_trained(out)
    assert not network.training
    task = SegmentationTask.load_from_checkpoint(out / "best.ckpt", map_location="cpu").eval()
    dataset = make_dataset(check_inputs(tiny_config(stores, out)), tiny_config(stores, out), "eval")
    batch = next(iter(DataLoader(dataset, batch_size=3)))
    with torch.inference_mode():
        a = forward(network, meta["model"], batch["frames"], batch["shift"], batch["target_depth"])
        b = task(batch["frames"], batch["shift"], batch["target_depth"])
        again, _ = load_trained(out)
        c = forward(again, meta["model"], batch["frames"], batch["shift"], batch["target_depth"])
    assert a.shape == (3, 3, SIZE[1], SIZE[0])
    assert torch.equal(a, b) and torch.equal(a, c)


def test_dataset_in_two_dataloader_workers_gives_the_same_items(stores: dict[str, Path], tmp_path: Path) -> None:
    config = tiny_config(stores, tmp_path / "x")
    dataset = make_dataset(check_inputs(config), config, "train")
    inline = list(DataLoader(dataset, batch_size=2, num_workers=0))
    workers = list(DataLoader(dataset, batch_size=2, num_workers=2))
    assert len(inline) == len(workers) == math.ceil(len(dataset) / 2)
    for a, b in zip(inline, workers, strict=True):
        assert a["recording"] == b["recording"] and torch.equal(a["sample"], b["sample"])
        for key in ("frames", "label", "shift", "target_depth"):
            assert torch.equal(a[key].nan_to_num(-1), b[key].nan_to_num(-1)), key
    item = dataset[0]
    assert item["frames"].shape == (5, 3, SIZE[1], SIZE[0]) and item["shift"].shape == (4, SIZE[1], SIZE[0], 2)


def test_still_and_temporal_models_read_no_registration(stores: dict[str, Path], tmp_path: Path) -> None:
    for name, frames in (("unet-random", 1), ("t-atte-random", 5)):
        config = tiny_config(stores, tmp_path / name, name, registration=None)
        item = make_dataset(check_inputs(config), config, "train")[0]
        assert "shift" not in item and item["frames"].shape[0] == frames


@pytest.mark.slow
def test_resume_continues_from_last_checkpoint(stores: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "unet"
    first = run(tiny_config(stores, out, "unet-random", epochs=1))
    assert first.epochs_run == 1 and not first.resumed
    second = run(tiny_config(stores, out, "unet-random", epochs=2, resume=True))
    assert second.resumed and second.epochs_run == 2
    meta = json.loads((out / "model.json").read_text())
    assert [e["epoch"] for e in meta["history"]] == [0, 1]  # the first run's validation survived the resume
    assert (out / "dvclive/plots/metrics/val/loss.tsv").read_text().count("\n") == 3
    with pytest.raises(TrainError, match="cannot resume.*width"):
        run(tiny_config(stores, out, "unet-random", epochs=3, resume=True, width=1 / 8))


@pytest.mark.slow
def test_one_training_validates_each_store_once(stores: dict[str, Path], tmp_path: Path) -> None:
    """raw, sequences and registration are each opened and validated once in the training process (num_workers=0):
    not per split, per label count, in setup() and again when the dataset first reads."""
    forget_opened()  # the module's fixtures opened the stores already
    before = validation_count()
    run(tiny_config(stores, tmp_path / "x", num_workers=0))
    assert validation_count() - before == 3  # each of the three stores is opened, so once each
    run(tiny_config(stores, tmp_path / "y", num_workers=0))
    assert validation_count() - before == 3  # and not again for a second training on the same, unchanged stores


def test_a_fresh_run_clears_its_own_files_but_refuses_foreign_ones(stores: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "folder"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(TrainError, match="refusing to train into"):
        run(tiny_config(stores, out, "unet-random"))
    assert (out / "notes.txt").read_text() == "mine"


# -------------------------------------------------------------------------------------------- bad inputs
def test_spatial_temporal_model_without_registration(stores: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(TrainError, match="spatial-temporal model.*--registration"):
        run(tiny_config(stores, tmp_path / "x", registration=None))
    assert not (tmp_path / "x").exists()  # failed before touching the output


def test_a_precision_the_device_cannot_run(stores: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(TrainError, match=r"'16-mixed' cannot run on cpu.*Choose one of 32-true, bf16-mixed"):
        run(tiny_config(stores, tmp_path / "x", precision="16-mixed", accelerator="cpu"))
    assert not (tmp_path / "x").exists()  # failed before touching the output


def test_pose_source_the_registration_lacks(stores: dict[str, Path], tmp_path: Path) -> None:
    # the data contract's one registration/samples check (data_schema.registration.check_matches) raises it
    with pytest.raises(StoreError, match="no registration for pose source .gt.*refined, wheel") as info:
        run(tiny_config(stores, tmp_path / "x", "st-gru-random-gt"))
    assert "croptrail register" in str(info.value)


def test_registration_of_other_sequences(stores: dict[str, Path], tmp_path: Path) -> None:
    other = tmp_path / "sequences.zarr"
    sequences(
        SequencesConfig.model_validate(
            {
                "raw": str(stores["raw"]),
                "out": str(other),
                "seed": 7,
                "spacings": {"regular": {"delta_max": 1}, "random": {"delta_max": 6, "variants": 2}},
                "splits": {"by": "recording", "fractions": {"train": 1 / 3, "val": 1 / 3, "eval": 1 / 3}},
            }
        ),
    )
    with pytest.raises(StoreError, match="other samples.*re-run `croptrail register`"):
        run(tiny_config(stores, tmp_path / "x", sequences=str(other)))


def test_labels_outside_the_class_list(stores: dict[str, Path], tmp_path: Path) -> None:
    raw = tmp_path / "raw.zarr"
    shutil.copytree(stores["raw"], raw)
    for name in zarr.open_group(str(raw), mode="r").group_keys():
        zarr.open_group(str(raw / name), mode="r+").attrs["class_names"] = ["background", "plant"]
    with pytest.raises(TrainError, match=r"frame \d+ holds label ids \[2\] outside the 2 classes"):
        run(tiny_config(stores, tmp_path / "x", "unet-random", raw=str(raw)))


def test_unknown_spacing_and_split(stores: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(TrainError, match="no spacing mode 'jitter'.*random, regular"):
        run(tiny_config(stores, tmp_path / "x", "unet-jitter"))
    with pytest.raises(TrainError, match="no split 'valid'"):
        run(tiny_config(stores, tmp_path / "x", "unet-random", val_split="valid"))


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"size": [100, 96]}, "multiples of 16"),
        ({"model": "resnet"}, "--model: 'resnet' is not one of"),
        ({"experiment": "unet-random", "model": "st-gru"}, "give one or the other"),
        ({"epochs": 2, "val_every": 3}, "no validation would run"),
        ({"steps": 10, "val_every_steps": 11}, "no validation would run"),
        ({"steps": 10, "val_every_steps": 4}, "not a multiple of val_every_steps=4"),
        ({"epochs": 3, "val_every_steps": 2}, "val_every_steps=2 is for step budgets"),
        ({"seeds": []}, "train.seeds is empty.*at least one seed"),
        ({"seeds": [0, 1, 1, 2]}, r"lists seed\(s\) \[1\] more than once"),
        ({"batchsize": 3}, "unknown key 'train.batchsize'"),
    ],
)
def test_bad_parameters_are_params_errors(overrides: dict[str, object], message: str, tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text("train: {}\n")  # the stage's defaults, not this checkout's params.yaml
    with pytest.raises(ParamsError, match=message):
        stage_config("train", TrainConfig, params, overrides)
    assert issubclass(ParamsError, CroptrailError)


# ------------------------------------------------------------------------------------------ step budgets
@pytest.mark.slow
def test_step_budget_runs_exactly_that_many_steps_with_a_per_step_schedule(
    stores: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "steps"
    summary = run(
        tiny_config(
            stores, out, "unet-random", epochs=None, steps=6, val_every_steps=2, decay_steps=2, max_train_batches=None
        )
    )
    meta = json.loads((out / "model.json").read_text())
    assert summary.steps == meta["steps"] == 6
    assert meta["budget"]["steps"] == 6 and meta["budget"]["epochs"] is None and meta["budget"]["decay_steps"] == 2
    assert [e["step"] for e in meta["history"]] == [2, 4, 6]  # every 2 steps, across epoch boundaries, and at the end
    assert summary.epochs_run >= 1  # 6 training samples at batch 2: 3 batches per epoch
    ckpt = torch.load(out / "best.ckpt", map_location="cpu", weights_only=False)
    scheduler = ckpt["lr_schedulers"][0]
    assert scheduler["step_size"] == 2 and scheduler["last_epoch"] == ckpt["global_step"]  # stepped per optimizer step
    assert scheduler["_last_lr"][0] == pytest.approx(1e-3 * 0.8 ** (ckpt["global_step"] // 2))


def test_epoch_runs_convert_step_size_to_steps(stores: dict[str, Path], tmp_path: Path) -> None:
    config = tiny_config(stores, tmp_path / "x", "unet-random", epochs=2, step_size=3)
    assert config.steps is None and config.schedule_steps(batches_per_epoch=2) == 6
    assert tiny_config(stores, tmp_path / "x", steps=50, epochs=None).schedule_steps(2) == 10  # steps / 5
    assert TrainConfig.model_validate({}).steps == 80  # neither given: params.yaml's default budget
    assert TrainConfig.model_validate({"steps": None}).epochs == 8  # steps unset, no epochs: the default epochs


@pytest.mark.slow
def test_steps_and_epochs_that_conflict(stores: dict[str, Path], tmp_path: Path) -> None:
    # 6 training samples (random spacing, 2 variants) at batch 2 = 3 batches per epoch: 2 epochs end after 6 steps
    with pytest.raises(
        TrainError,
        match=r"train.steps=10 and train.epochs=2 conflict.*3 batch\(es\) per epoch.*"
        r"set epochs to null",
    ):
        run(
            tiny_config(
                stores, tmp_path / "x", "unet-random", epochs=2, steps=10, val_every_steps=2, max_train_batches=None
            )
        )
    assert not (tmp_path / "x").exists()
    summary = run(
        tiny_config(stores, tmp_path / "y", "unet-random", epochs=3, steps=5, val_every_steps=5, max_train_batches=None)
    )  # 3 epochs hold 9 steps: no conflict, the steps decide
    assert summary.steps == 5


def test_default_output_folder_holds_the_seed(stores: dict[str, Path]) -> None:
    config = TrainConfig.model_validate({"experiment": "t-atte-regular", "preset": "glasshouse", "seed": 2})
    assert config.out_dir == Path("checkpoints/glasshouse/t-atte-regular/seed2")


# --------------------------------------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_cli_train_and_its_errors(stores: dict[str, Path], tmp_path: Path) -> None:
    runner = CliRunner()
    args = [
        "train",
        "--experiment",
        "unet-random",
        "--raw",
        str(stores["raw"]),
        "--sequences",
        str(stores["sequences"]),
        "--out",
        str(tmp_path / "unet"),
        "--width",
        "0.0625",
        "--epochs",
        "1",
        "--max-train-batches",
        "1",
        "--threads",
        "1",
        "--no-progress",
    ]
    result = runner.invoke(app, [*args, "--size", "64x48"])
    assert result.exit_code == 0, result.output
    assert "trained unet-random" in result.output and (tmp_path / "unet" / "model.json").exists()
    for size, message in (("100x96", "multiples of 16"), ("64-48", "write WIDTHxHEIGHT")):
        bad = runner.invoke(app, [*args, "--size", size])
        assert bad.exit_code == 2 and message in bad.output and "Traceback" not in bad.output, bad.output
