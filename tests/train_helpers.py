"""Helpers of the train and evaluate tests: tiny but real stores, and tiny training configs.

Three simulated field recordings of one second at 128x96 (labels every 5th frame, so 3 labelled frames each),
extracted, split one recording per split, sequenced (regular; random with 2 variants) and registered with a
poses store made from the raw wheel and ground-truth poses (``reg_helpers``: refined = ground truth). Built
once per test module in a few seconds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from reg_helpers import write_poses_from_raw

from stages.extract import ExtractConfig
from stages.extract import run as extract
from stages.register import RegisterConfig
from stages.register import run as register
from stages.sequences import SequencesConfig
from stages.sequences import run as sequences
from stages.simulate import SimulateConfig
from stages.simulate import run as simulate
from stages.train import TrainConfig

#: Network input of the tests: the smallest 4:3 size UNet takes (sides multiples of 16).
SIZE = (64, 48)
SPLITS = {"train": 1 / 3, "val": 1 / 3, "eval": 1 / 3}


def build_stores(
    base: Path, *, sources: tuple[str, ...] = ("wheel", "refined"), seed: int = 0, preset: str = "field"
) -> dict[str, Path]:
    base.mkdir(parents=True, exist_ok=True)
    bags = base / "bags"
    simulate(
        SimulateConfig.model_validate(
            {
                "preset": preset,
                "out": str(bags),
                "recordings": 3,
                "duration": 1.0,
                "width": 128,
                "height": 96,
                "fps": 15.0,
                "label_every": 5,
                "seed": seed,
            }
        ),
    )
    raw = base / "raw.zarr"
    extract(ExtractConfig(inputs=[str(bags)], out=str(raw)))
    seq = base / "sequences.zarr"
    sequences(
        SequencesConfig.model_validate(
            {
                "raw": str(raw),
                "out": str(seq),
                "seed": seed,
                "spacings": {"regular": {"delta_max": 1}, "random": {"delta_max": 6, "variants": 2}},
                "splits": {"by": "recording", "fractions": SPLITS},
            }
        ),
    )
    poses = write_poses_from_raw(raw, base / "poses.zarr")
    reg = base / "registration.zarr"
    register(
        RegisterConfig(raw=str(raw), poses=str(poses), sequences=str(seq), out=str(reg), sources=list(sources)),
    )
    return {"raw": raw, "sequences": seq, "poses": poses, "registration": reg}


def tiny_config(
    stores: dict[str, Path], out: Path, experiment: str = "st-atte-random-refined", **kwargs: Any
) -> TrainConfig:
    values: dict[str, Any] = {
        "experiment": experiment,
        "raw": str(stores["raw"]),
        "sequences": str(stores["sequences"]),
        "registration": str(stores["registration"]),
        "out": str(out),
        "size": SIZE,
        "width": 1 / 16,
        "epochs": 1,
        "batch_size": 2,
        "max_train_batches": 2,
        "threads": 1,
    }
    values.update(kwargs)
    return TrainConfig.model_validate(values)
