"""Experiment names: ``<model>-<spacing>[-<odometry>]`` <-> (model, spacing, pose source).

One string names one training (a DVC matrix item, a folder under ``checkpoints/<preset>/``, a table cell of
``croptrail evaluate``): ``st-atte-random-refined`` is ST-Atte trained on random spacing with Δ from the refined
poses, ``t-gru-regular`` is T-GRU trained on regular spacing. Only the spatial-temporal (``st-``) models use
odometry, so only their names carry it; left out, it is ``refined`` (the paper's RGB-D odometry). The spacing
is any group name of ``sequences.zarr`` (it may contain ``-``); the odometry is one of the pose sources of
``poses.zarr``.

What a model *is* (still / temporal / registered) is :mod:`models.trained`'s: evaluate and predict need it too.
"""

from __future__ import annotations

from dataclasses import dataclass

from data_schema.spec import POSE_SOURCES
from models.recurrent import MODEL_NAMES
from models.trained import is_registered, is_still
from stages.train.errors import TrainError

#: Pose source of an ST model whose experiment name gives none (the paper's refined RGB-D odometry).
DEFAULT_ODOMETRY = "refined"


@dataclass(frozen=True)
class Experiment:
    model: str
    spacing: str
    #: pose source of Δ; None for models that use no registration
    odometry: str | None = None

    def __post_init__(self) -> None:
        if self.model not in MODEL_NAMES:
            raise TrainError(f"unknown model {self.model!r}: choose one of {', '.join(MODEL_NAMES)}")
        if is_registered(self.model):
            if self.odometry is None:
                object.__setattr__(self, "odometry", DEFAULT_ODOMETRY)
            if self.odometry not in POSE_SOURCES:
                raise TrainError(f"unknown odometry {self.odometry!r}: choose one of {', '.join(POSE_SOURCES)}")
        else:
            object.__setattr__(self, "odometry", None)  # T and still-image models use no registration
        if not self.spacing:
            raise TrainError("an experiment needs a spacing mode (a group of sequences.zarr, e.g. random or regular)")

    @property
    def name(self) -> str:
        return f"{self.model}-{self.spacing}" + (f"-{self.odometry}" if self.odometry else "")

    @property
    def registered(self) -> bool:
        return is_registered(self.model)

    @property
    def still(self) -> bool:
        return is_still(self.model)


def parse_experiment(name: str) -> Experiment:
    """``st-atte-random-wheel`` -> Experiment("st-atte", "random", "wheel"); a clear error for anything else."""
    text = name.strip()
    model = next((m for m in sorted(MODEL_NAMES, key=len, reverse=True) if text.startswith(m + "-")), None)
    if model is None:
        raise TrainError(
            f"experiment {name!r} does not start with a model name: write <model>-<spacing>[-<odometry>] with model "
            "one of "
            f"{', '.join(MODEL_NAMES)} (e.g. st-atte-random-refined, unet-random, t-gru-regular)"
        )
    rest = text[len(model) + 1 :]
    odometry = None
    head, _, tail = rest.rpartition("-")
    if head and tail in POSE_SOURCES:
        rest, odometry = head, tail
    if odometry is not None and not is_registered(model):
        raise TrainError(
            f"experiment {name!r}: {model} uses no registration, so its name takes no odometry; write {model}-{rest}"
        )
    return Experiment(model, rest, odometry)
