"""The error type of ``croptrail evaluate``."""

from __future__ import annotations

from data_schema.errors import CroptrailError


class EvaluateError(CroptrailError):
    """The evaluation cannot run: a trained folder is missing or does not fit the data set or the tables."""
