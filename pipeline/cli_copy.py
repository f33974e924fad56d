"""``croptrail copy``: copy a store between disk and object storage, validated and committed like a stage's output."""

from __future__ import annotations

import time
from typing import Annotated

import typer

from data_schema.storage.location import check_access, is_remote
from data_schema.store import copy_store, size_on_disk
from pipeline.app import JsonOption, friendly_errors
from pipeline.summary import Summary


@friendly_errors
def copy(
    source: Annotated[str, typer.Argument(metavar="SOURCE", help="A croptrail store: a path or URL.")],
    dest: Annotated[str, typer.Argument(metavar="DEST", help="Where the copy goes: a path or URL.")],
    as_json: JsonOption = False,
) -> None:
    """Copy a store (e.g. publish data/field/raw.zarr to s3://...): validated, written all or nothing, committed.

    A store uploaded with another tool (aws s3 sync, gsutil) has no commit record, and croptrail refuses to read
    it: copy it with this command instead. Layout, attributes and provenance are kept; one shard at a time.
    """
    for where, write in ((source, False), (dest, True)):
        if is_remote(where):
            check_access(where, write=write)
    started = time.perf_counter()
    copied = copy_store(source, dest)
    seconds = time.perf_counter() - started
    size = size_on_disk(copied.path)
    shown = Summary(
        {
            "command": "copy",
            "source": source,
            "out": copied.path,
            "kind": copied.kind,
            "groups": len(copied.groups),
            "bytes": size,
            "seconds": seconds,
        }
    )
    megabytes = f", {size / 1e6:.1f} MB" if size is not None else ""
    shown.line(
        f"copied the {copied.kind} store {source} -> {copied.path} ({len(copied.groups)} groups{megabytes}, "
        f"{seconds:.1f} s)"
    )
    shown.emit(as_json)
