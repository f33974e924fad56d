"""Integrity of stored chunks: find the corrupted ones, and name them when a read meets one.

Every array croptrail writes ends each chunk in a crc32c of its compressed bytes
(:func:`data_schema.store.chunk_codecs`), and zarr's sharding codec ends each shard file in an index that
carries its own crc32c. zarr checks both on every read and raises a plain ``ValueError`` ("Stored and
computed checksum do not match") when they disagree; :func:`is_checksum_error` recognises exactly that one.

:func:`verify_store` (``croptrail info --verify``) decodes every chunk of every array, one storage file (shard,
or chunk for unsharded arrays) at a time, so memory stays at one shard. A file that fails is looked at closer:
its index checksum first (a broken index makes every chunk of the shard unreadable: reported once, for the
file), then each chunk on its own. A missing file is *not* reported: zarr leaves out chunks equal to the fill
value (e.g. the labels of unannotated frames), so absence is legal and counted only. A zero-byte file is
reported: zarr never writes one, and reading it silently yields fill values.

:func:`corrupted_chunk_error` is what :func:`data_schema.store.read` raises instead of zarr's ``ValueError``: a
:class:`~data_schema.errors.CorruptedChunkError` naming the store, array, chunk and file, and what to do.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import google_crc32c  # zarr's own dependency (its crc32c codec)
import numpy as np
import zarr
from zarr.codecs import BytesCodec, Crc32cCodec, ShardingCodec
from zarr.core.metadata import ArrayV3Metadata
from zarr.storage import LocalStore

from data_schema.errors import CorruptedChunkError
from data_schema.spec import ATTR_KEY, WRITER_STAGE

if TYPE_CHECKING:
    from data_schema.store import Store, ZArray

#: The start of the message of the ``ValueError`` zarr's crc32c codec raises on a mismatch (zarr 3.1).
CHECKSUM_MISMATCH = "Stored and computed checksum do not match"

#: Errors a damaged chunk of an old store (no chunk checksum) can give while zstd or the bytes codec decode it.
_DECODE_ERRORS = (ValueError, RuntimeError)

Chunk = tuple[int, ...]


def is_checksum_error(exc: BaseException) -> bool:
    """Whether ``exc`` is zarr's crc32c mismatch (and not any other ``ValueError``)."""
    return isinstance(exc, ValueError) and str(exc).startswith(CHECKSUM_MISMATCH)


@dataclass(frozen=True)
class CorruptChunk:
    """One provably corrupted piece of an array: a chunk, or a whole file (its shard index, or an empty file)."""

    #: the array's path inside the store, e.g. ``field_0000/rgb``
    array: str
    #: the chunk's index in the array's chunk grid (frame 3 of an image array: ``(3, 0, 0, 0)``); None: every
    #: chunk of the file (a broken shard index, or a zero-byte file)
    chunk: Chunk | None
    #: the file under the store holding it, e.g. ``field_0000/rgb/c/0/0/0/0``
    file: str
    reason: str

    def to_json(self) -> dict[str, Any]:
        return {
            "array": self.array,
            "chunk": None if self.chunk is None else list(self.chunk),
            "file": self.file,
            "reason": self.reason,
        }

    def describe(self) -> str:
        where = "every chunk" if self.chunk is None else f"chunk {self.chunk}"
        return f"array {self.array!r} {where} (file {self.file}): {self.reason}"


@dataclass
class VerifyReport:
    """What ``croptrail info --verify`` found in one store."""

    path: str
    arrays: int = 0
    #: storage files the metadata allows (shards, or chunks of unsharded arrays), and how many exist
    files_expected: int = 0
    files_present: int = 0
    chunks_decoded: int = 0
    bytes_read: int = 0
    #: arrays written before chunk checksums: a damaged chunk there may decode to wrong values unnoticed
    unchecksummed: list[str] = field(default_factory=list)
    corrupt: list[CorruptChunk] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.corrupt

    def to_json(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "ok": self.ok,
            "arrays": self.arrays,
            "files_expected": self.files_expected,
            "files_present": self.files_present,
            "chunks_decoded": self.chunks_decoded,
            "bytes_read": self.bytes_read,
            "unchecksummed_arrays": self.unchecksummed,
            "corrupted": len(self.corrupt),
            "corrupt": [c.to_json() for c in self.corrupt],
        }


# ------------------------------------------------------------------------------------------ array layout


def _metadata(array: ZArray) -> ArrayV3Metadata:
    meta = array.metadata
    assert isinstance(meta, ArrayV3Metadata), "croptrail stores are zarr v3"  # open_store opens zarr_format=3
    return meta


def _sharding(array: ZArray) -> ShardingCodec | None:
    codecs = _metadata(array).codecs
    return codecs[0] if codecs and isinstance(codecs[0], ShardingCodec) else None


def checksummed(array: ZArray) -> bool:
    """Whether every chunk of ``array`` ends in a crc32c (stores written before the checksums have none)."""
    sharding = _sharding(array)
    codecs = sharding.codecs if sharding is not None else _metadata(array).codecs
    return any(isinstance(c, Crc32cCodec) for c in codecs)


def _file_grid(array: ZArray) -> tuple[int, ...]:
    """The shape of one storage file's region: the shard, or the chunk of an unsharded array."""
    return tuple(array.shards) if array.shards else tuple(array.chunks)


def _file_key(array: ZArray, unit: Chunk) -> str:
    """The file of storage unit ``unit`` under the store, e.g. ``field_0000/rgb/c/0/0/0/0``."""
    key = _metadata(array).chunk_key_encoding.encode_chunk_key(unit)
    return f"{array.path}/{key}" if array.path else key


def _store_root(array: ZArray) -> Path | None:
    store = array.store
    return Path(store.root) if isinstance(store, LocalStore) else None


def _region(shape: Sequence[int], grid: Sequence[int], unit: Chunk) -> tuple[slice, ...]:
    return tuple(slice(u * g, min((u + 1) * g, n)) for u, g, n in zip(unit, grid, shape, strict=True))


def _units(shape: Sequence[int], grid: Sequence[int]) -> Iterator[Chunk]:
    return itertools.product(*(range(math.ceil(n / g)) for n, g in zip(shape, grid, strict=True)))


def _units_of(array: ZArray, selection: Any) -> list[Chunk]:
    """The storage units a basic selection (ints, slices, ``...``) touches; every unit for anything else."""
    shape, grid = tuple(array.shape), _file_grid(array)
    sel = selection if isinstance(selection, tuple) else (selection,)
    if any(s is Ellipsis for s in sel):
        at = next(i for i, s in enumerate(sel) if s is Ellipsis)
        sel = sel[:at] + (slice(None),) * (len(shape) - len(sel) + 1) + sel[at + 1 :]
    sel = sel + (slice(None),) * (len(shape) - len(sel))
    ranges: list[range] = []
    for s, n, g in zip(sel, shape, grid, strict=False):
        lo, hi = 0, n - 1
        if isinstance(s, int | np.integer):
            lo = hi = int(s) % n if n else 0
        elif isinstance(s, slice):
            picked = range(*s.indices(n))
            if not picked:
                return []
            lo, hi = min(picked[0], picked[-1]), max(picked[0], picked[-1])
        ranges.append(range(lo // g, hi // g + 1))
    return list(itertools.product(*ranges))


# ------------------------------------------------------------------------------------------ finding them


def _index_broken(path: Path, sharding: ShardingCodec, chunks_per_shard: int) -> bool | None:
    """Whether a shard file's index fails its crc32c; None when the index is not the (bytes, crc32c) at the end
    that zarr writes by default (then it cannot be told apart here)."""
    codecs = sharding.index_codecs
    if sharding.index_location.value != "end" or not (
        len(codecs) == 2 and isinstance(codecs[0], BytesCodec) and isinstance(codecs[1], Crc32cCodec)
    ):
        return None
    size = 16 * chunks_per_shard + 4
    with path.open("rb") as f:
        f.seek(0, 2)
        if f.tell() < size:
            return True
        f.seek(-size, 2)
        tail = f.read(size)
    return int(google_crc32c.value(tail[:-4])) != int.from_bytes(tail[-4:], "little")


def _reason(exc: BaseException) -> str:
    if is_checksum_error(exc):
        return "checksum mismatch"
    return f"does not decode ({type(exc).__name__}: {exc})"


def _check_unit(array: ZArray, unit: Chunk, report: VerifyReport | None) -> list[CorruptChunk]:
    """Decode one storage unit; on failure, find which of its chunks (or its index) is broken."""
    shape, grid = tuple(array.shape), _file_grid(array)
    key = _file_key(array, unit)
    root = _store_root(array)
    path = root / key if root is not None else None
    if path is not None:
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            size = None
        if report is not None:
            report.files_present += size is not None
            report.bytes_read += size or 0
        if size == 0:
            return [CorruptChunk(array.path, None, key, "empty file (0 bytes; zarr never writes one)")]
    region = _region(shape, grid, unit)
    chunk_grid = tuple(array.chunks)
    chunks = [
        tuple(r.start // c + i for r, c, i in zip(region, chunk_grid, offset, strict=True))
        for offset in itertools.product(
            *(range(math.ceil((r.stop - r.start) / c)) for r, c in zip(region, chunk_grid, strict=True))
        )
    ]
    try:
        array[region]
    except _DECODE_ERRORS as exc:
        shard_error = exc
    else:
        if report is not None:
            report.chunks_decoded += len(chunks)
        return []
    sharding = _sharding(array)
    if sharding is not None and path is not None:
        per_shard = math.prod(s // c for s, c in zip(grid, chunk_grid, strict=True))
        if _index_broken(path, sharding, per_shard):
            return [CorruptChunk(array.path, None, key, "shard index checksum mismatch")]
    found: list[CorruptChunk] = []
    for chunk in chunks:
        try:
            array[_region(shape, chunk_grid, chunk)]
        except _DECODE_ERRORS as exc:
            found.append(CorruptChunk(array.path, chunk, key, _reason(exc)))
        else:
            if report is not None:
                report.chunks_decoded += 1
    return found or [CorruptChunk(array.path, None, key, _reason(shard_error))]


def find_corrupt(array: ZArray, units: Sequence[Chunk] | None = None) -> list[CorruptChunk]:
    """The corrupted chunks of ``array`` within storage ``units`` (shard-grid indices; all of them when None)."""
    todo = list(_units(array.shape, _file_grid(array))) if units is None else units
    return [c for unit in todo for c in _check_unit(array, unit, None)]


def store_arrays(store: Store) -> Iterator[tuple[str, ZArray]]:
    """Every array of a validated store, as (path under the store, array), in group then spec order."""
    for name, group in store.groups.items():
        for spec in store.spec.arrays:
            if spec.path in group:
                array = group[spec.path]
                assert isinstance(array, zarr.Array)  # validation made sure of it
                yield f"{name}/{spec.path}", array


def count_files(store: Store) -> int:
    """How many storage files :func:`verify_store` looks at (the size of its progress bar)."""
    grids = ((a.shape, _file_grid(a)) for _, a in store_arrays(store))
    return sum(math.prod(math.ceil(n / g) for n, g in zip(shape, grid, strict=True)) for shape, grid in grids)


def verify_store(store: Store, advance: Callable[[], None] | None = None) -> VerifyReport:
    """Decode every chunk of every array of ``store``, one storage file at a time; ``advance()`` after each file."""
    report = VerifyReport(path=store.path)
    for name, array in store_arrays(store):
        report.arrays += 1
        if not checksummed(array):
            report.unchecksummed.append(name)
        for unit in _units(array.shape, _file_grid(array)):
            report.files_expected += 1
            report.corrupt += _check_unit(array, unit, report)
            if advance is not None:
                advance()
    return report


# ------------------------------------------------------------------------------------------ naming them


def _kind_of(array: ZArray) -> str | None:
    try:
        meta = zarr.open_group(array.store, mode="r").attrs.get(ATTR_KEY)
    except Exception:  # the message is built on an error path already: a damaged root only loses the hint
        return None
    return str(meta.get("schema")) if isinstance(meta, Mapping) else None


def corrupted_chunk_error(array: ZArray, selection: Any, cause: BaseException) -> CorruptedChunkError:
    """The error a read of ``array[selection]`` that failed its checksum (``cause``) raises: it names the store,
    the array, the (first) corrupted chunk and its file, and says to verify and re-run the writing stage."""
    root = _store_root(array)
    store = str(root) if root is not None else str(array.store)
    found = find_corrupt(array, _units_of(array, selection))
    kind = _kind_of(array)
    writer = WRITER_STAGE.get(kind or "", "the stage that wrote it")
    if found:
        first = found[0]
        more = f" (and {len(found) - 1} more in this read)" if len(found) > 1 else ""
        what = f"{first.describe()}{more}"
    else:  # the failing bytes are no longer there (rewritten meanwhile): name the read
        what = f"array {array.path!r} read {selection!r}: {_reason(cause)}"
    return CorruptedChunkError(
        f"{store}: corrupted data: {what}. The bytes on disk are not the bytes written (disk, copy or transfer "
        f"damage). Run `croptrail info --verify {store}` to list every corrupted chunk, then re-run `{writer}` "
        "to rewrite the store (or restore it from a copy)."
    )
