"""The error types of the data contract.

Every croptrail error derives from :class:`CroptrailError` so that the CLI can turn any of them into a
one-paragraph message instead of a traceback. The base lives here, in the lowest layer, because every
other layer may raise it and ``data_schema`` imports nothing of croptrail.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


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


class OutputLockedError(CroptrailError):
    """Another run is writing the same output: its lock (``.X.lock`` beside ``X``) is held.

    The message names the other process (pid, host, command, since), the lock file and what to do.
    """


class DiskFullError(CroptrailError):
    """An output could not be written for lack of space (ENOSPC/EDQUOT): the partial output is removed, the
    previous one kept; the message names the output, "no space left on device" and the free space."""


#: What pydantic puts before the message of a ValueError / AssertionError raised in a validator.
_PYDANTIC_PREFIXES = ("Value error, ", "Assertion failed, ")


def pydantic_message(error: Mapping[str, Any]) -> str:
    """One pydantic error's message for the user: without pydantic's "Value error, " prefix, and a choice error
    as "'foo' is not one of header, receive"."""
    message = str(error["msg"])
    for prefix in _PYDANTIC_PREFIXES:
        message = message.removeprefix(prefix)
    if error.get("type") == "literal_error":
        expected = str((error.get("ctx") or {}).get("expected", ""))
        choices = ", ".join(c.strip().strip("'") for c in expected.replace(" or ", ",").split(",") if c.strip())
        return f"{error.get('input')!r} is not one of {choices}"
    return message
