"""Experiment names for ``croptrail train``: the shared parser of :mod:`models.trained.experiments`, its errors as
:class:`~stages.train.errors.TrainError` (what train's callers catch)."""

from __future__ import annotations

from models.trained.errors import ExperimentError
from models.trained.experiments import DEFAULT_ODOMETRY, FORM, Experiment
from models.trained.experiments import parse_experiment as _parse
from stages.train.errors import TrainError

__all__ = ["DEFAULT_ODOMETRY", "FORM", "Experiment", "parse_experiment"]


def parse_experiment(name: str) -> Experiment:
    """``st-atte-random-wheel`` -> Experiment("st-atte", "random", "wheel"); else a TrainError naming the part."""
    try:
        return _parse(name)
    except ExperimentError as exc:
        raise TrainError(str(exc)) from None
