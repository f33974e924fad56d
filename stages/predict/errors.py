"""The error types of ``croptrail predict``."""

from __future__ import annotations

from data_schema.errors import CroptrailError


class OverlayError(CroptrailError, ValueError):
    """A predictions output (MCAP, video) cannot be written: a bad path, palette or frame."""


class PredictError(CroptrailError):
    """Predictions cannot be made: no input (or two), an input the model cannot take, no usable pose source for an ST
    model, an output path that cannot be written."""
