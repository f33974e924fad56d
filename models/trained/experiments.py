"""Experiment names: ``<model>-<spacing>[-<odometry>]`` <-> (model, spacing, pose source).

One string names one training (a DVC matrix item, a folder under ``checkpoints/<preset>/``, a table cell of
``croptrail evaluate``): ``st-atte-random-refined`` is ST-Atte trained on random spacing with Δ from the refined
poses, ``t-gru-regular`` is T-GRU trained on regular spacing. Only the spatial-temporal (``st-``) models use
odometry, so only their names carry it; left out, it is ``refined`` (the paper's RGB-D odometry). The spacing
is any group name of ``sequences.zarr`` (it may contain ``-``); the odometry is one of the pose sources of
``poses.zarr``.

Parsed here, below the stages, so that train and evaluate (and predict) read experiment names the same way without
one stage importing another; what a model *is* (still / temporal / registered) is :mod:`models.trained.identity`'s.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

from data_schema.spec import POSE_SOURCES
from models.recurrent import MODEL_NAMES
from models.trained.errors import ExperimentError
from models.trained.identity import is_registered, is_still

TrainError = ExperimentError  # the name this module's messages were written with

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


#: How an experiment is written, for the error messages.
FORM = "<model>-<spacing>[-<odometry>] (e.g. st-atte-random-refined, unet-random, t-gru-regular)"


def parse_experiment(name: str) -> Experiment:
    """``st-atte-random-wheel`` -> Experiment("st-atte", "random", "wheel"); else an error naming the wrong part."""
    text = name.strip()
    if text in MODEL_NAMES:
        form = f"{text}-<spacing>-<odometry>" if is_registered(text) else f"{text}-<spacing>"
        example = f"{text}-random-{DEFAULT_ODOMETRY}" if is_registered(text) else f"{text}-random"
        raise TrainError(f"experiment {name!r} names a model but no spacing mode: write {form}, e.g. {example}")
    model = next((m for m in sorted(MODEL_NAMES, key=len, reverse=True) if text.startswith(m + "-")), None)
    if model is None:
        raise TrainError(f"experiment {name!r} does not start with a model name: {_unknown_model(text)}; write {FORM}")
    rest = text[len(model) + 1 :]
    odometry = None
    head, _, tail = rest.rpartition("-")
    if head and tail in POSE_SOURCES:
        rest, odometry = head, tail
    elif head and is_registered(model) and (close := difflib.get_close_matches(tail, POSE_SOURCES, n=1, cutoff=0.75)):
        raise TrainError(
            f"experiment {name!r}: the odometry {tail!r} is unknown (did you mean {close[0]!r}, "
            f"{model}-{head}-{close[0]}?); the pose sources are {', '.join(POSE_SOURCES)}. If {rest!r} is a spacing "
            f"mode, name the odometry too: {model}-{rest}-{DEFAULT_ODOMETRY}"
        )
    if odometry is not None and not is_registered(model):
        raise TrainError(
            f"experiment {name!r}: {model} uses no registration, so its name takes no odometry; write {model}-{rest}"
        )
    return Experiment(model, rest, odometry)


def _unknown_model(text: str) -> str:
    """Which leading part of ``text`` was meant as the model, and the closest model name."""
    parts = text.split("-")
    prefixes = ["-".join(parts[:2]), parts[0]] if len(parts) > 2 else [parts[0]]
    for prefix in prefixes:
        close = difflib.get_close_matches(prefix, MODEL_NAMES, n=1, cutoff=0.6)
        if close:
            return f"{prefix!r} is not a model name (did you mean {close[0]!r}?)"
    part = prefixes[0] if parts[0] in ("st", "t") else parts[0]
    return f"{part!r} is not a model name; the models are {', '.join(MODEL_NAMES)}"
