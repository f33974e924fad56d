"""Which extract run a store derives from, so that stores of different runs are never mixed.

Every store downstream of ``raw.zarr`` (sequences, poses, registration) holds frame *indices* into it.
Indices are only meaningful against the very frames they were made from: re-extracting with another
sync tolerance or odometry-gap rule can drop or shift frames, and every index after that point would
silently address another image. So each derived store records ``attrs["croptrail"]["extract_run"]``,
the fingerprint of the raw store it was made from, and readers compare it before using the indices.

The fingerprint is content-based, not a timestamp: recording names, camera stamps, labelled flags and
image sizes — exactly what frame indices refer to. Re-extracting the same bags with the same settings
gives the same fingerprint (nothing downstream is invalidated); any change of the frame list does not.
It reads only the small per-frame arrays, never the images.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np

from data_schema.errors import StoreError
from data_schema.spec import WRITER_STAGE
from data_schema.storage.location import portable
from data_schema.store import Store, array_at, read

#: Key of the fingerprint inside a derived store's ``attrs["croptrail"]``.
EXTRACT_RUN_KEY = "extract_run"


def raw_fingerprint(raw: Store) -> str:
    """Fingerprint of a raw store's frame lists (16 hex digits)."""
    if raw.kind != "raw":
        raise StoreError(f"{raw.path} is a {raw.kind} store; a fingerprint of the frame lists needs the raw store.")
    digest = hashlib.sha256()
    for name in sorted(raw.groups):
        group = raw.groups[name]
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(read(array_at(group, "stamp_ns")), dtype="<i8").tobytes())
        digest.update(np.ascontiguousarray(read(array_at(group, "labeled")), dtype=bool).tobytes())
        digest.update(json.dumps(group.attrs.get("image_size")).encode())
    return digest.hexdigest()[:16]


def extract_run(store: Store) -> str | None:
    """The extract run a store derives from: its own fingerprint for raw, the recorded one otherwise (or None)."""
    if store.kind == "raw":
        return raw_fingerprint(store)
    value = store.provenance.get(EXTRACT_RUN_KEY)
    return str(value) if value is not None else None


def require_same_extract_run(raw: Store, *derived: Store) -> str:
    """Raise a clear :class:`StoreError` unless every derived store records the raw store's fingerprint.

    A derived store that records no fingerprint (written by a tool that does not know about it) is
    accepted here; callers compare its content (e.g. the stamps) instead. Returns the fingerprint.
    """
    expected = raw_fingerprint(raw)
    for store in derived:
        found = extract_run(store)
        if found is not None and found != expected:
            raise StoreError(
                f"{store.path} was made from another extract run than {raw.path} (extract fingerprint {found}, "
                f"but {raw.path} has {expected}): its frame indices would address the wrong images. Re-run "
                f"`{WRITER_STAGE[store.kind]}` on {raw.path}, or pass the raw store it was made from."
            )
    return expected


def provenance_inputs(**stores: Store) -> dict[str, Any]:
    """``{"<role>": {"path", "kind", "extract_run"}}`` for a derived store's provenance."""
    return {
        role: {"path": portable(s.path), "kind": s.kind, EXTRACT_RUN_KEY: extract_run(s)} for role, s in stores.items()
    }


def sequences_fingerprint(sequences: Store) -> str:
    """Fingerprint of a sequences store's samples (recordings, frames, splits of every spacing mode)."""
    if sequences.kind != "sequences":
        raise StoreError(f"{sequences.path} is a {sequences.kind} store, not a sequences store.")
    recordings = sequences.root.attrs.asdict().get("recordings", [])
    digest = hashlib.sha256(json.dumps(list(recordings) if isinstance(recordings, list) else []).encode())
    for name in sorted(sequences.groups):
        group = sequences.groups[name]
        digest.update(name.encode())
        for array in ("recording", "frames", "split"):
            digest.update(np.ascontiguousarray(read(array_at(group, array)), dtype="<i4").tobytes())
    return digest.hexdigest()[:16]
