"""The error type of ``croptrail sequences`` (a :class:`CroptrailError`: the CLI prints its message, no traceback)."""

from __future__ import annotations

from data_schema.errors import CroptrailError


class SequencesError(CroptrailError):
    """Sample sequences cannot be drawn: no labelled frames, a bad split list, impossible parameters."""
