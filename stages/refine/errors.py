"""The error type of ``croptrail refine``.

It derives from :class:`~data_schema.errors.CroptrailError`, so the CLI prints its message as one
paragraph (what, where, what to do) instead of a traceback.
"""

from __future__ import annotations

from data_schema.errors import CroptrailError


class RefineError(CroptrailError):
    """Refinement cannot go on: an unusable raw store, a recording without the streams it needs, bad params."""
