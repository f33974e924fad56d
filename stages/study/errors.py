"""The error type of ``croptrail study`` (a :class:`~data_schema.errors.CroptrailError`: the CLI prints it cleanly)."""

from __future__ import annotations

from data_schema.errors import CroptrailError


class StudyError(CroptrailError):
    """The study cannot run: a model file or a store of an earlier step is missing or does not fit."""
