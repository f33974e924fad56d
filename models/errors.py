"""The error type of the models layer (a :class:`~data_schema.errors.CroptrailError`, so the CLI prints it cleanly)."""

from __future__ import annotations

from data_schema.errors import CroptrailError


class ModelError(CroptrailError, ValueError):
    """A model cannot take the request: an input size it cannot process, an unknown name, labels out of range."""


class RegistrationError(CroptrailError, ValueError):
    """Inputs that cannot be registered: wrong shapes, non-finite or non-rigid poses, bad intrinsics."""
