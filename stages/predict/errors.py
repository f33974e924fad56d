"""The error type of ``croptrail predict``."""

from __future__ import annotations

from data_schema.errors import CroptrailError


class PredictError(CroptrailError):
    """Predictions cannot be made: no input (or two), an input the model cannot take, no usable pose source for an ST
    model, an output path that cannot be written."""
