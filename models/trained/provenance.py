"""Whether a trained folder was trained on the very stores it is about to be scored on (evaluate, robustness)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from data_schema.provenance import raw_fingerprint, sequences_fingerprint
from data_schema.raw import RawStore
from data_schema.sequences import SequencesStore


def trained_elsewhere(path: Path, meta: dict[str, Any], raw: RawStore, sequences: SequencesStore) -> str | None:
    """Why ``path`` (its ``model.json`` ``meta``) was not trained on ``raw`` and ``sequences``, or None when it was:
    only then were the eval recordings held out of its training."""
    provenance = meta.get("provenance") or {}
    seq = provenance.get("sequences_fingerprint")
    run_of = ((provenance.get("inputs") or {}).get("raw") or {}).get("extract_run")
    here = sequences_fingerprint(sequences.store)
    if seq is None:
        return f"{path} (its model.json records no training stores)"
    if seq != here:
        return f"{path} (sequences fingerprint {seq}, here {here})"
    extract_run = raw_fingerprint(raw.store)
    if run_of is not None and run_of != extract_run:
        return f"{path} (raw extract run {run_of}, here {extract_run})"
    return None
