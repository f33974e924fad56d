"""The error type of ``croptrail register`` (a :class:`CroptrailError`: the CLI prints its message, no traceback)."""

from __future__ import annotations

from data_schema.errors import CroptrailError


class RegisterError(CroptrailError):
    """Shift matrices cannot be computed: mismatched stores, a missing pose source, bad poses or depth."""
