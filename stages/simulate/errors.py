"""The error type of ``croptrail simulate`` (a :class:`~data_schema.errors.CroptrailError`: printed cleanly)."""

from __future__ import annotations

from data_schema.errors import CroptrailError


class SimulateError(CroptrailError):
    """The simulation cannot run as asked (an output that exists, parameters that cannot be rendered)."""
