"""croptrail train with DDP: two CPU processes (gloo) at the tiny size, its samplers and seeds, and its bad input.

The DDP run is the real command (``croptrail train --strategy ddp --devices 2 --accelerator cpu``): Lightning's
launcher starts the second process by re-running it, as on a GPU machine. The validation split of the regular
spacing has 3 samples, so the two processes get uneven shares (2 and 1): the summed confusion matrix must still
count every sample once, and the logged val mIoU/wIoU must equal a single-process evaluation of the checkpoint.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from torch.utils.data import DataLoader
from train_helpers import SIZE, build_stores, tiny_config

from models.metrics import confusion_matrix, iou_per_class, mean_iou, weighted_iou
from models.trained import forward, load_trained
from stages.train import TrainError, run
from stages.train.data import SequenceDataModule, ShardSampler, check_inputs, make_dataset, rank_seed

#: DDP spawns processes per test (gloo on the CPU).
pytestmark = pytest.mark.slow

EXPERIMENT = "st-atte-regular-refined"  # regular spacing: 3 samples per split, uneven over 2 processes

gloo = pytest.mark.skipif(
    not (torch.distributed.is_available() and torch.distributed.is_gloo_available()),
    reason="this torch build has no torch.distributed gloo backend (DDP on CPU needs it)",
)


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return build_stores(tmp_path_factory.mktemp("ddp-stores"))


def _croptrail() -> str:
    return str(Path(sys.executable).with_name("croptrail"))


@pytest.mark.slow
@gloo
def test_two_cpu_processes_train_reload_and_validate_as_one_process(stores: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "LOCAL_RANK", "WORLD_SIZE", "NODE_RANK")}
    command = [
        _croptrail(),
        "train",
        "--experiment",
        EXPERIMENT,
        "--raw",
        str(stores["raw"]),
        "--sequences",
        str(stores["sequences"]),
        "--registration",
        str(stores["registration"]),
        "--out",
        str(out),
        "--size",
        f"{SIZE[0]}x{SIZE[1]}",
        "--width",
        "0.0625",
        "--epochs",
        "1",
        "--batch-size",
        "2",
        "--threads",
        "1",
        "--accelerator",
        "cpu",
        "--devices",
        "2",
        "--strategy",
        "ddp",
        "--no-progress",
    ]
    done = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "GLOBAL_RANK: 1, MEMBER: 2/2" in done.stderr  # there really were two processes
    meta = json.loads((out / "model.json").read_text())
    assert meta["distributed"]["processes"] == 2
    assert meta["distributed"]["val_samples_per_process"] == [2, 1]  # uneven shares, nothing padded
    assert meta["distributed"]["train_samples_per_process"] == 1
    assert sorted(p.name for p in out.iterdir()) == ["best.ckpt", "dvclive", "last.ckpt", "model.json"]

    # one process: the checkpoint DDP saved, loaded by the trained-model API, on the whole validation split
    network, loaded = load_trained(out, "cpu")
    config = tiny_config(stores, tmp_path / "unused", experiment=EXPERIMENT)
    dataset = make_dataset(check_inputs(config), config, "val")
    k = len(loaded["classes"])
    matrix = torch.zeros(k, k, dtype=torch.int64)
    with torch.inference_mode():
        for batch in DataLoader(dataset, batch_size=2):
            logits = forward(network, loaded["model"], batch["frames"], batch.get("shift"), batch.get("target_depth"))
            matrix += confusion_matrix(logits.argmax(1), batch["label"], k)
    assert int(matrix.sum()) > 0
    best = meta["best"]["metrics"]
    # the confusion matrices are integer sums, so the metrics agree exactly; the logged values are float32, and a
    # weighted sum taken in another order may round to the neighbouring float32 (one ulp: ~2e-9 at 0.025)
    f32 = lambda v: float(torch.tensor(float(v), dtype=torch.float32))  # noqa: E731 - a one-line cast
    assert best["val/miou"] == f32(mean_iou(matrix))
    wiou = f32(weighted_iou(matrix, torch.tensor(loaded["class_weights"])))
    assert best["val/wiou"] == pytest.approx(wiou, rel=2.0**-23, abs=0)
    for name, iou in zip(loaded["classes"], iou_per_class(matrix).tolist(), strict=True):
        assert best[f"val/iou/{name}"] == pytest.approx(f32(iou), abs=0, nan_ok=True)


@pytest.mark.slow
def test_each_rank_reads_its_own_disjoint_shuffled_share(stores: dict[str, Path], tmp_path: Path) -> None:
    """The data module's loaders under a 2-process trainer: the train shares are disjoint, shuffled per epoch
    and the same on a rerun; the validation shares cover every sample exactly once, without padding."""
    config = tiny_config(stores, tmp_path / "out", experiment="unet-random")  # 6 training samples
    inputs = check_inputs(config)

    def shares(epoch: int) -> list[list[tuple[str, int]]]:
        seen = []
        for rank in (0, 1):
            module = SequenceDataModule(config, inputs)
            module.trainer = SimpleNamespace(global_rank=rank, world_size=2)  # type: ignore[assignment]  # what the loaders read
            module.setup()
            loader = module.train_dataloader()
            loader.sampler.set_epoch(epoch)  # type: ignore[attr-defined]  # Lightning calls it every epoch
            seen.append([(r, int(s)) for b in loader for r, s in zip(b["recording"], b["sample"], strict=True)])
        return seen

    first, again, later = shares(0), shares(0), shares(1)
    assert len(first[0]) == len(first[1]) == 3
    assert not set(first[0]) & set(first[1])
    assert first == again  # a rerun reads the same
    assert first != later  # the next epoch reshuffles
    assert sorted(first[0] + first[1]) == sorted(later[0] + later[1])  # 6 samples, world 2: none dropped

    for size in (1, 3, 7):
        parts = [list(ShardSampler(size, rank, 2)) for rank in (0, 1)]
        assert sorted(parts[0] + parts[1]) == list(range(size))
        assert [len(ShardSampler(size, rank, 2)) for rank in (0, 1)] == [len(p) for p in parts]


def test_rank_seeds_differ_per_rank_and_repeat() -> None:
    seeds = [rank_seed(0, r) for r in range(4)]
    assert len(set(seeds)) == 4
    assert seeds == [rank_seed(0, r) for r in range(4)]
    assert rank_seed(1, 0) != rank_seed(0, 0)


@pytest.mark.parametrize(("devices", "nodes"), [(4, 1), (2, 2)])
def test_more_processes_than_samples_is_refused_before_launching(
    stores: dict[str, Path], tmp_path: Path, devices: int, nodes: int
) -> None:
    """regular spacing: 3 samples per split; 4 processes (4 devices, or 2 devices on 2 nodes) are refused with the
    split sizes, the process count and what to change, before anything is launched or written."""
    out = tmp_path / "out"
    config = tiny_config(
        stores, out, experiment=EXPERIMENT, accelerator="cpu", devices=devices, num_nodes=nodes, strategy="ddp"
    )
    with pytest.raises(TrainError) as caught:
        run(config)
    message = str(caught.value)
    assert "DDP with 4 processes" in message
    assert "'train' split" in message and "'val' split" in message and "has 3" in message
    assert "--devices" in message
    assert not out.exists()
