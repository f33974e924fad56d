"""The error type of ``croptrail train``."""

from __future__ import annotations

from data_schema.errors import CroptrailError


class TrainError(CroptrailError):
    """Training cannot start or finish: missing or mismatched inputs, an empty split, an unusable output folder."""
