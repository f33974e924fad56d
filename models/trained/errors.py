"""The error type of the trained-model API (a :class:`~data_schema.errors.CroptrailError`: the CLI prints it cleanly).

One type for every stage that loads a trained folder (evaluate, robustness, nuisances, predict), so that none of them
re-wraps another stage's error: its message already names the folder and what to do; two refinements of it for
experiment names and comparisons.
"""

from __future__ import annotations

from data_schema.errors import CroptrailError


class TrainedModelError(CroptrailError):
    """A trained folder cannot be used: no model.json, another format, a damaged or foreign checkpoint, or inputs
    (Δ, classes) the model cannot take."""


class ExperimentError(TrainedModelError):
    """An experiment name that names no model, spacing or pose source."""


class ScoringError(TrainedModelError):
    """The evaluations cannot be compared as asked (e.g. experiments trained with different seeds)."""
