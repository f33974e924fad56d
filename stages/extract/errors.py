"""The error types of ``croptrail extract``.

They derive from :class:`~data_schema.errors.CroptrailError` so that the CLI prints their message as a
paragraph for the user instead of a traceback; the messages therefore say what was found, what was
expected and what can be done about it.
"""

from __future__ import annotations

from data_schema.errors import CroptrailError


class ExtractError(CroptrailError):
    """Extraction from a bag cannot go on (unreadable bag, missing topic, undecodable message, ...)."""


class DecodeError(ExtractError):
    """One message's payload cannot be turned into an image: unsupported encoding, wrong size, corrupt bytes."""
