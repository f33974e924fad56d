"""All-or-nothing stores on object storage (S3, GCS, any fsspec filesystem): a temporary prefix, committed by
writing the store's root ``zarr.json`` last.

Object stores have no rename, so ``data_schema.storage.atomic``'s ``os.replace`` does not carry over. A store at ``URL``
(``s3://bucket/dir/raw.zarr``) is written like this instead:

1. **Temporary prefix.** Everything is written under the sibling prefix ``URL-parent/.raw.zarr.tmp-<8 hex>``,
   beside its writer marker ``.raw.zarr.tmp-<hex>.writer.json`` (pid, host, start, command; written first).
   Workers in other processes or on other machines attach to the temporary prefix by URL and write their own
   groups. Nothing a reader opens points there, so a writer killed while writing leaves ``URL`` untouched.
2. **Staged.** When the stage finished and the new store validated, the commit record (a commit id, the time,
   the writer, the object count and bytes) is added to the temporary's root attributes as :data:`COMMIT_ATTR`:
   from now on the temporary is complete, and a run that finds it after a crash finishes the commit instead of
   discarding it.
3. **Replace.** The old store's root ``zarr.json`` is deleted first (from here on neither croptrail nor zarr,
   xarray or any other reader can open ``URL`` as a store), then its other objects, then every object of the
   temporary but its root ``zarr.json`` is copied to ``URL`` (server-side copies on S3/GCS).
4. **Commit.** The root ``zarr.json``, carrying the commit record, is copied **last**: that single PUT makes
   the store visible, complete. The temporary prefix and its marker are removed.

croptrail's readers (``open_store``, ``croptrail info``, every stage, the ``Dataset``) also refuse a remote store
whose root lacks the commit record, naming why (half-written, being replaced, or copied there by another tool)
and what to do. So a reader that opens ``URL`` sees the complete old store, the complete new one, or a clear
refusal; never a mix. What this does not give (and a rename on disk does): a reader that opened the *old* store
and is still reading when step 3 runs can meet deleted objects. Write each version to its own URL
(``s3://b/runs/<run-id>/raw.zarr``) where long readers overlap with rewrites.

**Recovery.** Each write first looks at its output's siblings: a temporary whose writer ran on this host and
died is removed, or, when it was staged (step 2 done) and ``URL`` has no committed root, its commit is finished.
A temporary of a live writer, or of another host, is kept and reported (another host's liveness cannot be seen
from here); one without a marker is removed once older than ``data_schema.storage.atomic.STALE_UNMARKED_S``.

**Not here:** an output lock. Object stores have no advisory locks; two runs writing the same URL at once are
not refused (each commit is complete, the last one wins, but their replaces can interleave). Run one writer per
output URL (DVC and the dask recipe do).
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from datetime import UTC, datetime
from typing import Any

from data_schema.errors import StoreError
from data_schema.storage.atomic import (
    MARKER_SUFFIX,
    STALE_UNMARKED_S,
    AbortedWrite,
    Writer,
    human_size,
    record_aborted,
    record_committed,
    register_sweeper,
    signals_deferred,
)
from data_schema.storage.location import access_error, check_access, filesystem, parent_and_name

log = logging.getLogger("croptrail.outputs")

#: The root attribute holding a remote store's commit record; its root ``zarr.json`` is the last object written.
COMMIT_ATTR = "croptrail_commit"
ROOT_META = "zarr.json"

#: Temporary prefixes this process is writing now (its own recovery never touches them).
_ACTIVE: set[str] = set()
#: Temporary prefixes of failed writes, removed again once the workers stopped (they may have written on).
_ABANDONED: dict[str, Any] = {}


def sweep_abandoned() -> None:
    """Remove again the prefixes of failed writes (``data_schema.storage.atomic.sweep_abandoned`` calls this)."""
    for tmp_path, fs in list(_ABANDONED.items()):
        with suppress(Exception):  # at exit, or after an interrupt: best effort; the next run recovers the rest
            _discard(fs, tmp_path)
        _ABANDONED.pop(tmp_path, None)


register_sweeper(sweep_abandoned)


def _fs(url: str) -> tuple[Any, str]:
    """The filesystem and path of ``url``, with its listings cache dropped (other processes write here)."""
    fs, path = filesystem(url)
    with suppress(Exception):
        fs.invalidate_cache()
    return fs, path


def _objects(fs: Any, path: str) -> dict[str, int]:
    """Every object under ``path``, as key relative to it -> size in bytes."""
    found = fs.find(path, detail=True)
    prefix = path.rstrip("/") + "/"
    return {
        key[len(prefix) :]: int(info.get("size") or 0)
        for key, info in found.items()
        if key.startswith(prefix) and info.get("type", "file") != "directory"
    }


def _root_attrs(fs: Any, path: str) -> dict[str, Any] | None:
    """The attributes of the zarr root at ``path``; None when it has no root ``zarr.json``."""
    try:
        data = json.loads(fs.cat_file(f"{path}/{ROOT_META}"))
    except FileNotFoundError:
        return None
    except (ValueError, UnicodeDecodeError):
        return {}
    attrs = data.get("attributes") if isinstance(data, dict) else None
    return attrs if isinstance(attrs, dict) else {}


def read_commit(url: str) -> dict[str, Any] | None:
    """The commit record of the remote store at ``url``; None when it has none (uncommitted, or no store)."""
    fs, path = _fs(url)
    try:
        attrs = _root_attrs(fs, path)
    except Exception as exc:
        raise access_error(url, exc, "reading the store's root metadata") from None
    record = (attrs or {}).get(COMMIT_ATTR)
    return record if isinstance(record, dict) else None


def require_committed(url: str, *, hint: str) -> dict[str, Any]:
    """The commit record of ``url``; a :class:`StoreError` when there is no store or an uncommitted one."""
    check_access(url, write=False)
    commit = read_commit(url)
    if commit is not None:
        return commit
    fs, path = _fs(url)
    try:
        present = bool(fs.exists(path) and _objects(fs, path))
    except Exception as exc:
        raise access_error(url, exc, "opening a store") from None
    if not present:
        raise StoreError(f"no store at {url}: nothing is stored under that prefix.{hint}")
    if _root_attrs(fs, path) is not None:
        raise StoreError(
            f"{url} is not committed: its root has no '{COMMIT_ATTR}' record, so croptrail did not write it there "
            "(a store copied by another tool, e.g. `aws s3 sync`, is not known to be complete). Write it with the "
            f"stage itself (its --out can be this URL), or copy it there with `croptrail copy SOURCE {url}`."
        )
    raise StoreError(
        f"{url} is not committed: it has objects but no root zarr.json, so it is half-written (its writer was "
        "killed while replacing it) or being replaced right now. croptrail refuses to read it. Wait for the running "
        f"write, or re-run the stage that writes it: its next run finishes or removes the interrupted write.{hint}"
    )


# --------------------------------------------------------------------------------------------- writing


@contextmanager
def atomic_prefix(url: str, *, refuse: Callable[[str], None] | None = None) -> Iterator[str]:
    """Yield the URL of an empty temporary prefix beside ``url`` to write a store into; on success it is committed
    to ``url`` (module docstring), otherwise removed, ``url`` left as it was.

    The endpoint, credentials and bucket are checked first (a clear error before any work), then abandoned
    temporaries are recovered, then ``refuse(url)`` may veto replacing what is there.
    """
    check_access(url, write=True)
    parent, name = parent_and_name(url)
    for note in recover(url):
        log.warning(note)
    if refuse is not None:
        refuse(url)
    fs, _ = _fs(url)
    tmp = f"{parent}/.{name}.tmp-{uuid.uuid4().hex[:8]}"
    _, tmp_path = filesystem(tmp)
    writer = Writer.this_process()
    marked = committed = interrupted = False
    try:
        # A signal during the marker's PUT is held until it is known whether the object exists: the clean-up below
        # then removes it. (Let through, it would leave a marker without a temporary prefix.)
        with signals_deferred():
            try:
                fs.pipe_file(tmp_path + MARKER_SUFFIX, writer.to_json().encode())
            except Exception as exc:
                raise access_error(url, exc, "writing the writer marker") from None
            marked = True
            _ACTIVE.add(tmp_path)
        yield tmp
        with signals_deferred():
            commit(tmp, url, writer)
            committed = True
            record_committed(url)
    except Exception:
        raise
    except BaseException:  # Ctrl-C, SIGTERM: recorded for the CLI's one-line notice
        interrupted = True
        raise
    finally:
        if marked and not committed:
            with signals_deferred():
                _discard(fs, tmp_path)
                _ABANDONED[tmp_path] = fs
                if interrupted:
                    kept = False
                    with suppress(Exception):  # the notice only: never a second error on the way out
                        kept = read_commit(url) is not None
                    record_aborted(AbortedWrite(url, tmp, kept))
        _ACTIVE.discard(tmp_path)


def commit(tmp: str, url: str, writer: Writer) -> dict[str, Any]:
    """Stage the finished temporary ``tmp`` (its commit record added to its root), then replace ``url`` with it."""
    import zarr

    fs, tmp_path = _fs(tmp)
    objects = _objects(fs, tmp_path)
    objects.pop(ROOT_META, None)  # the record counts every object but the root it is written into
    record = {
        "commit": uuid.uuid4().hex,
        "committed": datetime.now(UTC).isoformat(timespec="seconds"),
        "writer": json.loads(writer.to_json()),
        "objects": len(objects),
        "bytes": sum(objects.values()),
    }
    zarr.open_group(tmp, mode="r+", zarr_format=3).attrs[COMMIT_ATTR] = record  # rewrites the temporary's zarr.json
    _replace(fs, tmp_path, filesystem(url)[1])
    return record


def _replace(fs: Any, tmp_path: str, dest_path: str) -> None:
    """Steps 3 and 4: old root first, old objects, copies, the new root last; then the temporary goes."""
    with suppress(FileNotFoundError):
        fs.rm_file(f"{dest_path}/{ROOT_META}")  # first: from here on nobody opens the old store
    old = [f"{dest_path}/{key}" for key in _objects(fs, dest_path)] if fs.exists(dest_path) else []
    if old:
        fs.rm(old)
    keys = sorted(k for k in _objects(fs, tmp_path) if k != ROOT_META)
    if keys:
        fs.copy([f"{tmp_path}/{k}" for k in keys], [f"{dest_path}/{k}" for k in keys])
    fs.copy(f"{tmp_path}/{ROOT_META}", f"{dest_path}/{ROOT_META}")  # last: the store is committed
    _discard(fs, tmp_path)


def _discard(fs: Any, tmp_path: str) -> None:
    """Remove a temporary prefix, then its writer marker."""
    with suppress(FileNotFoundError):
        keys = [f"{tmp_path}/{k}" for k in _objects(fs, tmp_path)]
        if keys:
            fs.rm(keys)
    with suppress(FileNotFoundError):
        fs.rm(tmp_path, recursive=True)
    with suppress(FileNotFoundError):
        fs.rm_file(tmp_path + MARKER_SUFFIX)


# --------------------------------------------------------------------------------------------- recovery


def recover(url: str) -> list[str]:
    """Finish or remove the abandoned temporaries of ``url`` (module docstring); returns what it did, one line each."""
    parent, name = parent_and_name(url)
    fs, parent_path = _fs(parent)
    _, dest_path = filesystem(url)
    pattern = re.compile(rf"^\.{re.escape(name)}\.tmp-[0-9a-f]{{8}}$")
    try:
        entries = fs.ls(parent_path, detail=False)
    except FileNotFoundError:
        return []
    except Exception as exc:
        raise access_error(url, exc, "listing the store's folder") from None
    tmps: dict[str, bool] = {}  # temporary prefix -> has a writer marker
    for entry in entries:
        base = str(entry).rstrip("/").rpartition("/")[2]
        if base.endswith(MARKER_SUFFIX) and pattern.match(base[: -len(MARKER_SUFFIX)]):
            tmps[f"{parent_path}/{base[: -len(MARKER_SUFFIX)]}"] = True
        elif pattern.match(base):
            tmps.setdefault(f"{parent_path}/{base}", False)
    notes: list[str] = []
    for tmp_path, marked in sorted(tmps.items()):
        if tmp_path in _ACTIVE:
            continue
        shown = f"{parent}/{tmp_path.rpartition('/')[2]}"
        if marked:
            try:
                writer = Writer.parse(fs.cat_file(tmp_path + MARKER_SUFFIX))
            except FileNotFoundError:
                writer = None
            alive = writer.alive() if writer is not None else False
            if writer is not None and alive is None:
                notes.append(f"kept {shown}: it is being written (or was left) by {writer.describe()}, another host")
                continue
            if writer is not None and alive and writer.pid != os.getpid():
                notes.append(f"kept {shown}: its writer {writer.describe()} is still running")
                continue
            why = f"by {writer.describe()}, which is no longer running" if writer else "by a writer (unreadable marker)"
        else:
            age = _age_s(fs, tmp_path)
            if age is not None and age < STALE_UNMARKED_S:
                notes.append(f"kept {shown}: it has no writer marker and is only {age:.0f} s old")
                continue
            why = "without a writer marker"
        if _staged(fs, tmp_path) and not _committed_at(fs, dest_path):
            _replace(fs, tmp_path, dest_path)
            notes.append(f"finished committing {url} from {shown}, a complete store whose commit was cut short {why}")
            continue
        size = sum(_objects(fs, tmp_path).values()) if fs.exists(tmp_path) else 0
        _discard(fs, tmp_path)
        notes.append(f"removed {shown} ({human_size(size)}), a partial output left {why}")
    return notes


def _staged(fs: Any, tmp_path: str) -> bool:
    """Whether a temporary was staged (step 2 finished: its root carries the commit record)."""
    return isinstance((_root_attrs(fs, tmp_path) or {}).get(COMMIT_ATTR), dict)


def _committed_at(fs: Any, path: str) -> bool:
    return isinstance((_root_attrs(fs, path) or {}).get(COMMIT_ATTR), dict)


def _age_s(fs: Any, tmp_path: str) -> float | None:
    """Seconds since the newest object of a temporary was written; None where the filesystem does not say."""
    newest = None
    with suppress(Exception):
        for info in fs.find(tmp_path, detail=True).values():
            stamp = info.get("LastModified") or info.get("mtime") or info.get("created")
            if isinstance(stamp, datetime):
                value = stamp.timestamp()
            elif isinstance(stamp, int | float):
                value = float(stamp)
            else:
                continue
            newest = value if newest is None else max(newest, value)
    return None if newest is None else time.time() - newest


def verify_commit(url: str) -> list[str]:
    """Where a committed remote store differs from its commit record: object count or bytes (``info --verify``)."""
    record = read_commit(url)
    if record is None:
        return [f"{url}: its root has no '{COMMIT_ATTR}' record: it is not committed"]
    fs, path = _fs(url)
    found = _objects(fs, path)
    found.pop(ROOT_META, None)
    problems = []
    if len(found) != record.get("objects"):
        problems.append(f"{url}: {len(found)} objects, its commit record says {record.get('objects')}")
    size = sum(found.values())
    if size != record.get("bytes"):
        problems.append(f"{url}: {size} bytes, its commit record says {record.get('bytes')}")
    return problems
