"""The error types of the data contract.

Every croptrail error derives from :class:`CroptrailError` so that the CLI can turn any of them into a
one-paragraph message instead of a traceback. The base lives here, in the lowest layer, because every
other layer may raise it and ``data_schema`` imports nothing of croptrail.
"""

from __future__ import annotations


class CroptrailError(Exception):
    """An error whose message is written for the user: what went wrong, where, and what to do."""


class StoreError(CroptrailError):
    """A store is missing, of the wrong kind or version, or breaks the data contract."""


class GeometryError(CroptrailError):
    """A geometric request cannot be answered honestly (e.g. a stamp outside the pose coverage)."""


class CorruptedChunkError(StoreError):
    """A chunk's bytes on disk fail their checksum (or do not decode): the store is damaged, not the code.

    The message names the store, the array, the chunk index and the file, and says to run ``croptrail info
    --verify`` and re-run the stage that wrote the store.
    """
