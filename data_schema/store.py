"""Create, open and describe croptrail stores: the data contract of ``spec.py`` applied to zarr v3.

Stores are written atomically: everything goes to a temporary sibling directory, which is validated
against the spec and only then renamed over the destination, so a killed or failed run leaves the
previous output intact. Readers validate kind, version and array layout before handing out data.
A store can also live at an fsspec URL (``s3://``, ``gs://``, ``memory://``; ``data_schema.storage.location``): there
the temporary is a sibling prefix and a commit marker written last replaces the rename
(``data_schema.storage.remote``), and readers refuse a remote store without it.

Validation reads every group's and array's metadata, so it is done once per store and process:
:func:`open_store` keeps the validated :class:`Store` and hands it out again while the store's metadata
files are unchanged on disk (an atomic rewrite, or a hand edit in a test, gives them new inodes and
mtimes, and the store is validated afresh). The cache is per process: a forked DataLoader worker
validates and opens its own handles instead of reusing the parent's.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from data_schema.attrs import AttrsModel, as_attrs, jsonable
from data_schema.errors import StoreError
from data_schema.spec import ATTR_KEY, SPECS, WRITER_STAGE, ArraySpec, StoreSpec, fixed_size, spec_for
from data_schema.storage.atomic import atomic_directory
from data_schema.storage.location import access_error, filesystem, is_remote, normalize
from data_schema.storage.remote import atomic_prefix, read_commit, require_committed
from data_schema.storage.verify import corrupted_chunk_error, is_checksum_error

#: Frames per shard file for image-like arrays (one frame per chunk). ~30 keeps DVC's file count low
#: while a writer still holds whole shards in memory (a 640x480 RGB shard is ~28 MB).
DEFAULT_SHARD_FRAMES = 32

#: A zarr array of any dtype, as the typed readers hand them out (slicing reads only the chunks asked for).
ZArray: TypeAlias = "zarr.Array[Any]"


def read(array: ZArray, selection: Any = slice(None)) -> np.ndarray[Any, Any]:
    """``array[selection]`` as a numpy array (zarr types a read as array-or-scalar).

    A chunk failing its checksum raises :class:`~data_schema.errors.CorruptedChunkError` naming the store, array,
    chunk and file (zarr's own error is a bare ``ValueError``); any other error passes unchanged.
    """
    try:
        return np.asarray(array[selection])
    except ValueError as exc:
        if not is_checksum_error(exc):
            raise
        raise corrupted_chunk_error(array, selection, exc) from None


def read_many(requests: Sequence[tuple[ZArray, Any]]) -> list[np.ndarray[Any, Any]]:
    """``[array[selection] for array, selection in requests]``, fetched concurrently.

    zarr runs one read's chunk requests concurrently but several reads one after the other; on object storage every
    read then costs its own round trips. Gathered on zarr's event loop, the reads of a sample (its frames' runs
    and its label) overlap. Errors are :func:`read`'s (a failed gather is re-read one by one to name the chunk).
    """
    import asyncio

    from zarr.core.sync import sync

    async def gather() -> list[Any]:
        return list(await asyncio.gather(*(array.async_array.getitem(sel) for array, sel in requests)))

    if len(requests) < 2:
        return [read(array, sel) for array, sel in requests]
    try:
        return [np.asarray(result) for result in sync(gather())]
    except ValueError:
        return [read(array, sel) for array, sel in requests]


def array_at(group: zarr.Group, path: str) -> ZArray:
    """The array ``path`` of a validated group (an assertion, not a check: validation made sure of it)."""
    array = group[path]
    assert isinstance(array, zarr.Array), f"{path} is not an array"
    return array


def root_meta(root: zarr.Group) -> dict[str, Any]:
    """The root's ``croptrail`` provenance mapping (empty when there is none)."""
    meta = root.attrs.asdict().get(ATTR_KEY)
    return dict(meta) if isinstance(meta, Mapping) else {}


def software_version() -> str:
    try:
        return metadata.version("croptrail")
    except metadata.PackageNotFoundError:  # running from a source tree without installing
        return "0+unknown"


@dataclass
class Store:
    """A validated, read-only croptrail store."""

    path: str
    root: zarr.Group
    spec: StoreSpec
    groups: dict[str, zarr.Group]
    #: a remote store's commit record (``data_schema.storage.remote``: its ``commit`` id changes with every write); None
    #: on local disk. A long reader that must not overlap a rewrite compares it with ``remote.read_commit`` after.
    commit: dict[str, Any] | None = None

    @property
    def kind(self) -> str:
        return self.spec.kind

    @property
    def version(self) -> int:
        return int(self.provenance["version"])

    @property
    def provenance(self) -> dict[str, Any]:
        return root_meta(self.root)

    def group(self, name: str) -> zarr.Group:
        try:
            return self.groups[name]
        except KeyError:
            raise StoreError(
                f"{self.path} has no {'/'.join(self.spec.levels)} group {name!r}; "
                f"it has: {', '.join(self.groups) or 'none'}."
            ) from None


# --------------------------------------------------------------------------------------------- writing


class StoreWriter:
    """Builds a store in a temporary directory; arrays get their dims, dtype and units from the spec."""

    def __init__(
        self,
        tmp_path: str,
        spec: StoreSpec,
        provenance: Mapping[str, Any],
        root_attrs: Mapping[str, Any] | AttrsModel,
    ):
        self.spec = spec
        #: where the store is being written: a local path, or the URL of its temporary prefix (a plain string, so
        #: that worker jobs can carry it and ``attach`` to it)
        self.tmp_path = tmp_path
        self.root = zarr.open_group(tmp_path, mode="w", zarr_format=3)
        meta = {
            "schema": spec.kind,
            "version": spec.version,
            "software": software_version(),
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            **dict(provenance),
        }
        self.root.attrs.update({ATTR_KEY: jsonable(meta), **as_attrs(root_attrs)})

    @classmethod
    def attach(cls, tmp_path: str | os.PathLike[str], kind: str) -> StoreWriter:
        """Reopen a store that is being written, from another process, to add groups in parallel.

        Workers each write their own groups (whole shards), so no two processes touch one file.
        """
        writer = cls.__new__(cls)
        writer.spec = spec_for(kind)
        writer.tmp_path = normalize(tmp_path)
        try:
            writer.root = zarr.open_group(writer.tmp_path, mode="r+", zarr_format=3)
        except Exception as exc:
            if not is_remote(writer.tmp_path):
                raise
            error = access_error(writer.tmp_path, exc, "a worker opened the store being written")
            raise StoreError(
                f"{error} On a dask cluster every worker needs the storage settings the command has (set them in "
                "the workers' environment)."
            ) from None
        return writer

    def set_root_attrs(self, attrs: AttrsModel) -> None:
        """Add a model's attributes to the root, after the ``croptrail`` provenance (the order ``create_store``'s
        ``root_attrs`` gives them)."""
        self.root.attrs.update(as_attrs(attrs))

    def add_provenance(self, **entries: Any) -> None:
        """Add entries to the root's ``croptrail`` provenance once they are known (e.g. the recordings written)."""
        meta = self.root.attrs.get(ATTR_KEY)
        self.root.attrs[ATTR_KEY] = {**(dict(meta) if isinstance(meta, Mapping) else {}), **jsonable(entries)}

    def group(self, name: str, attrs: Mapping[str, Any] | AttrsModel | None = None) -> zarr.Group:
        """Create (or reopen) a leaf group; ``name`` has one part per spec level, joined by '/'.

        ``attrs`` is the kind's attrs model (``RawAttrs``, ``PosesAttrs``, ...) or, for tests and tools, a mapping.
        """
        parts = name.split("/")
        if len(parts) != len(self.spec.levels) or not all(parts):
            raise StoreError(
                f"group name {name!r} does not fit a {self.spec.kind} store, whose groups are "
                f"{'/'.join(self.spec.levels)}"
            )
        group = self.root
        for part in parts:
            group = group.require_group(part)
        values = as_attrs(attrs)
        if values:
            group.attrs.update(values)
        return group

    def create_array(
        self,
        group: zarr.Group,
        path: str,
        shape: tuple[int, ...],
        *,
        shard_frames: int = DEFAULT_SHARD_FRAMES,
        fill_value: Any = None,
    ) -> ZArray:
        """An empty array laid out per the contract: image-like arrays one frame per chunk, sharded.

        Every chunk ends in a crc32c checksum of its compressed bytes (:func:`chunk_codecs`); a shard's index
        carries one too (zarr's default ``index_codecs``), so a corrupted byte anywhere in a file fails its read.
        """
        spec = self.spec.array(path)
        if len(shape) != len(spec.dims):
            raise StoreError(f"array {path!r} needs {len(spec.dims)} dims {spec.dims}, got shape {shape}")
        chunks, shards = layout_for(spec, shape, shard_frames)
        parent, _, leaf = path.rpartition("/")
        target = group.require_group(parent) if parent else group
        array = target.create_array(
            leaf,
            shape=shape,
            chunks=chunks,
            shards=shards,
            dtype=spec.dtype,
            compressors=chunk_codecs(spec.zstd_level),
            dimension_names=list(spec.dims),
            fill_value=fill_value,
        )
        if spec.units is not None:
            array.attrs["units"] = spec.units
        if spec.description:
            array.attrs["description"] = spec.description
        return array

    def write_array(self, group: zarr.Group, path: str, data: np.ndarray, **kwargs: Any) -> ZArray:
        data = np.asarray(data)
        array = self.create_array(group, path, tuple(data.shape), **kwargs)
        if data.size:
            array[...] = data.astype(self.spec.array(path).dtype, copy=False)
        return array


def chunk_codecs(zstd_level: int) -> tuple[ZstdCodec, Crc32cCodec]:
    """The bytes-to-bytes codecs of every chunk: zstd, then a crc32c of the compressed bytes (decoded first, so a
    corrupted chunk fails its checksum before zstd sees it). Stores written before the checksums (no crc32c in
    their ``zarr.json``) still open: zarr reads each array's codecs from its metadata."""
    return ZstdCodec(level=zstd_level), Crc32cCodec()


def layout_for(
    spec: ArraySpec, shape: tuple[int, ...], shard_frames: int
) -> tuple[tuple[int, ...], tuple[int, ...] | None]:
    """Chunk and shard shapes: per-frame chunks in multi-frame shards for images, one chunk otherwise."""
    if not spec.is_image or spec.dims[0] == "y":  # a single image (raw robot_mask): one chunk
        return tuple(max(1, n) for n in shape), None
    first_image_axis = spec.dims.index("y")
    chunks = tuple(1 if axis < first_image_axis else max(1, n) for axis, n in enumerate(shape))
    shards = list(chunks)
    shards[0] = max(1, min(shard_frames, shape[0]))
    shards[1:first_image_axis] = [max(1, n) for n in shape[1:first_image_axis]]
    return chunks, tuple(shards)


@contextmanager
def create_store(
    path: str | os.PathLike[str],
    kind: str,
    *,
    provenance: Mapping[str, Any] | None = None,
    root_attrs: Mapping[str, Any] | AttrsModel | None = None,
) -> Iterator[StoreWriter]:
    """Write a store atomically: build it under a temporary name, validate it, then rename it into place.

    An existing *croptrail* store at ``path`` is replaced only after the new one validated; any other
    existing path is refused, so that a typo cannot delete a user's directory. At a remote URL the temporary
    is a sibling prefix committed by a marker written last (``data_schema.storage.remote``).
    """
    spec = spec_for(kind)
    where = normalize(path)

    def refuse(dest: str | Path) -> None:
        dest = str(dest)
        existing = _existing_kind(dest)
        if existing is None and _exists(dest):
            raise StoreError(
                f"refusing to write a {kind} store to {dest}: the path exists and is not a croptrail store. "
                "Choose another output path or remove it yourself."
            )
        if existing is not None and existing != kind:
            raise StoreError(
                f"refusing to write a {kind} store to {dest}: it holds a croptrail {existing!r} store, the output of "
                f"`{WRITER_STAGE.get(existing, existing)}`. Choose another output path."
            )

    if is_remote(where):
        with atomic_prefix(where, refuse=refuse) as tmp_url:
            writer = StoreWriter(tmp_url, spec, provenance or {}, root_attrs or {})
            yield writer
            _validate_root(zarr.open_group(tmp_url, mode="r"), spec, where=f"{where} (being written)")
        return
    with atomic_directory(where, refuse=refuse) as tmp:
        writer = StoreWriter(str(tmp), spec, provenance or {}, root_attrs or {})
        yield writer
        _validate_root(zarr.open_group(str(tmp), mode="r"), spec, where=f"{where} (being written)")


def _exists(where: str) -> bool:
    """Whether anything is at ``where`` (for a URL: any object under the prefix)."""
    if not is_remote(where):
        return Path(where).exists()
    fs, path = filesystem(where)
    return bool(fs.exists(path) and fs.find(path))


def _existing_kind(where: str) -> str | None:
    """The kind of the croptrail store at ``where`` (committed or not), or None when there is none (or something
    else)."""
    if not _exists(where):
        return None
    try:
        meta = zarr.open_group(where, mode="r").attrs.get(ATTR_KEY)
    except Exception:  # not a zarr group at all
        return None
    return str(meta.get("schema")) if isinstance(meta, Mapping) else None


def copy_store(src: str | os.PathLike[str], dest: str | os.PathLike[str]) -> Store:
    """Copy a validated store to ``dest`` (a path or URL) the way a stage writes one: all or nothing, validated,
    committed; the layout (chunks, shards, codecs), attributes and provenance are kept. For publishing a local
    store to object storage, or fetching one back."""
    source = open_store(src)
    root_attrs = {k: v for k, v in source.root.attrs.asdict().items() if k not in (ATTR_KEY, "croptrail_commit")}
    meta = root_meta(source.root)
    with create_store(dest, source.kind, root_attrs=root_attrs) as writer:
        writer.root.attrs[ATTR_KEY] = jsonable(meta)  # the source's provenance, as it was (not a new run's)
        for name, group in source.groups.items():
            target = writer.group(name, attrs=group.attrs.asdict())
            for spec in source.spec.arrays:
                if spec.path not in group:
                    continue
                array = array_at(group, spec.path)
                parent, _, leaf = spec.path.rpartition("/")
                holder = target.require_group(parent) if parent else target
                copy = holder.create_array(
                    leaf,
                    shape=array.shape,
                    chunks=array.chunks,
                    shards=array.shards,
                    dtype=array.dtype,
                    compressors=array.compressors,
                    dimension_names=list(getattr(array.metadata, "dimension_names", None) or ()),
                    fill_value=array.fill_value,
                    attributes=array.attrs.asdict(),
                )
                step = array.shards[0] if array.shards else max(1, array.shape[0]) if array.shape else 1
                for lo in range(0, array.shape[0] if array.shape else 1, step):  # one shard at a time: flat memory
                    region = slice(lo, lo + step)
                    if array.shape and array.shape[0]:
                        copy[region] = read(array, region)
                if not array.shape:
                    copy[...] = read(array)
    return open_store(dest, source.kind)


# --------------------------------------------------------------------------------------------- reading


#: Validated stores of this process: (pid, resolved path) -> (metadata stamp, store). See the module docstring.
_OPENED: dict[tuple[int, str], tuple[tuple[Any, ...], Store]] = {}
_VALIDATIONS = 0


def validation_count() -> int:
    """How many times this process validated a store (a test counts that each store is validated once)."""
    return _VALIDATIONS


def forget_opened() -> None:
    """Drop every cached store of this process: the next :func:`open_store` validates again."""
    _OPENED.clear()


def open_store(path: str | os.PathLike[str], kind: str | None = None) -> Store:
    """Open a store read-only and validate it; ``kind`` (when given) is the kind the caller needs.

    A local store opened before in this process, whose metadata is unchanged since, is not validated again.
    """
    if kind is not None:
        spec_for(kind)  # a clear error for a caller asking for a kind that does not exist
    where = normalize(path)
    key = (os.getpid(), os.path.realpath(where)) if not is_remote(where) else None
    if key is not None and key in _OPENED:
        stamp, cached = _OPENED[key]
        if _metadata_stamp(cached) == stamp:
            _check_kind(where, cached.kind, kind)
            return Store(path=where, root=cached.root, spec=cached.spec, groups=dict(cached.groups))
        del _OPENED[key]
    store = _open_and_validate(where, kind)
    if key is not None:
        _OPENED[key] = (_metadata_stamp(store), store)
    return store


def _metadata_stamp(store: Store) -> tuple[Any, ...]:
    """(inode, mtime_ns, size) of every metadata file and group directory the validation read: zarr rewrites a
    ``zarr.json`` atomically (a new inode), and a group or array added or removed changes its directory's mtime."""
    base = Path(store.path)
    paths = [base, base / "zarr.json"]
    for name in store.groups:
        parts = name.split("/")
        for depth in range(1, len(parts) + 1):
            paths += [base.joinpath(*parts[:depth]), base.joinpath(*parts[:depth], "zarr.json")]
        group_dir = base.joinpath(*parts)
        for array_spec in store.spec.arrays:
            paths += [group_dir / array_spec.path, group_dir / array_spec.path / "zarr.json"]
            if "/" in array_spec.path:
                paths.append(group_dir / array_spec.path.rpartition("/")[0])
    stamp: list[Any] = []
    for p in dict.fromkeys(paths):
        try:
            st = p.stat()
        except OSError:
            stamp.append(None)
            continue
        stamp.append((st.st_ino, st.st_mtime_ns, st.st_size))
    return tuple(stamp)


def _check_kind(where: str, found: str, wanted: str | None) -> None:
    if wanted is not None and found != wanted:
        raise StoreError(
            f"{where} is a croptrail {found!r} store, but a {wanted!r} store is needed here. "
            f"Pass the output of `{WRITER_STAGE[wanted]}` instead."
        )


def _open_and_validate(where: str, kind: str | None) -> Store:
    global _VALIDATIONS
    hint = (
        f" Run `{WRITER_STAGE[kind]}` to create it, or check the path." if kind in WRITER_STAGE else " Check the path."
    )
    commit = None
    if is_remote(where):
        commit = require_committed(where, hint=hint)
    elif not Path(where).exists():
        raise StoreError(f"no store at {where}: the path does not exist.{hint}")
    try:
        root = zarr.open_group(_read_store(where) if is_remote(where) else where, mode="r", zarr_format=3)
        _drop_listings(root)
    except Exception as exc:  # zarr raises several types for "not a group here"
        raise StoreError(
            f"{where} is not a zarr v3 store ({type(exc).__name__}: {exc}). croptrail stores are zarr v3 "
            "directories written by its stages; point at one of those (e.g. data/raw.zarr)."
        ) from None
    meta = root.attrs.get(ATTR_KEY)
    if not isinstance(meta, Mapping) or "schema" not in meta or "version" not in meta:
        raise StoreError(
            f"{where} is a zarr store but not a croptrail store: its root has no '{ATTR_KEY}' attribute "
            "with 'schema' and 'version'. It may have been written by another tool."
        )
    found_kind = str(meta["schema"])
    if found_kind not in SPECS:
        raise StoreError(f"{where} declares an unknown croptrail store kind {found_kind!r}; known: {', '.join(SPECS)}.")
    _check_kind(where, found_kind, kind)
    spec = spec_for(found_kind)
    _VALIDATIONS += 1
    groups = _validate_root(root, spec, where)
    return Store(path=where, root=root, spec=spec, groups=groups, commit=commit)


#: Bytes of object-storage reads each process keeps (per remote store opened): zarr.json documents, shard indexes
#: and recently read chunks. Every chunk read from a shard costs two requests (its index, then its bytes); with the
#: indexes and metadata cached, and a sample's frames shared with its neighbours, most become one or none.
REMOTE_READ_CACHE_BYTES = 64 * 2**20


def _read_store(url: str) -> Any:
    """A read-only zarr store for a remote URL, behind an in-memory LRU cache of its reads (zarr's CacheStore).

    The cache never outlives the opened :class:`Store`; a store rewritten meanwhile is a new commit, which a reader
    sees on its next ``open_store`` (a long reader can compare ``Store.commit``)."""
    from zarr.experimental.cache_store import CacheStore
    from zarr.storage import FsspecStore, MemoryStore

    return CacheStore(
        FsspecStore.from_url(url, read_only=True),
        cache_store=MemoryStore(),
        max_size=REMOTE_READ_CACHE_BYTES,
        cache_set_data=False,
    )


def open_group_read(where: str) -> zarr.Group:
    """A zarr group opened read-only without validation, for workers whose command validated the store already;
    a remote one reads through the same cache as :func:`open_store`'s."""
    where = normalize(where)
    return zarr.open_group(_read_store(where) if is_remote(where) else where, mode="r", zarr_format=3)


def _drop_listings(root: zarr.Group) -> None:
    """Forget the directory listings zarr's fsspec filesystem cached (s3fs keeps them per process, shared by every
    store of that filesystem): another process may have rewritten the store since this one last listed it."""
    store = root.store
    fs = getattr(getattr(store, "_store", store), "fs", None)  # a CacheStore wraps the FsspecStore
    invalidate = getattr(fs, "invalidate_cache", None)
    if callable(invalidate):
        invalidate()


def _validate_root(root: zarr.Group, spec: StoreSpec, where: str) -> dict[str, zarr.Group]:
    version = root_meta(root).get("version")
    if not isinstance(version, int):
        raise StoreError(f"{where}: the schema version {version!r} is not an integer; the store is damaged.")
    if version > spec.version:
        raise StoreError(
            f"{where} is a {spec.kind} store of schema version {version}, newer than the version {spec.version} "
            "this croptrail reads. Upgrade croptrail to read it."
        )
    if version < spec.version:
        raise StoreError(
            f"{where} is a {spec.kind} store of old schema version {version}; this croptrail reads version "
            f"{spec.version}. Re-run `{WRITER_STAGE[spec.kind]}` to rebuild it."
        )
    missing_root = [a for a in spec.root_attrs if a not in root.attrs]
    if missing_root:
        raise StoreError(f"{where}: the root lacks the required attrs {missing_root}; the store is incomplete.")
    try:
        groups = _leaf_groups(root, len(spec.levels))
    except Exception as exc:  # damaged group metadata: zarr raises JSON/KeyError/ValueError from deep inside
        raise StoreError(
            f"{where}: cannot list the {'/'.join(spec.levels)} groups ({type(exc).__name__}: {exc}); "
            f"the store is damaged. Re-run `{WRITER_STAGE[spec.kind]}`."
        ) from None
    if not groups:
        raise StoreError(f"{where}: the {spec.kind} store has no {'/'.join(spec.levels)} groups; it holds no data.")
    for name, group in groups.items():
        _validate_group(group, spec, f"{where}/{name}")
    return groups


def _leaf_groups(root: zarr.Group, depth: int) -> dict[str, zarr.Group]:
    level: dict[str, zarr.Group] = {"": root}
    for _ in range(depth):
        level = {f"{prefix}/{n}".lstrip("/"): g for prefix, parent in level.items() for n, g in sorted(parent.groups())}
    return level


def _validate_group(group: zarr.Group, spec: StoreSpec, where: str) -> None:
    missing_attrs = [a for a in spec.group_attrs if a not in group.attrs]
    if missing_attrs:
        raise StoreError(f"{where}: required attrs {missing_attrs} are missing; re-run `{WRITER_STAGE[spec.kind]}`.")
    sizes: dict[str, tuple[int, str]] = {}
    for array_spec in spec.arrays:
        try:
            array = group[array_spec.path]
        except KeyError:
            if array_spec.required:
                raise StoreError(
                    f"{where}: the required array {array_spec.path!r} is missing; the store is incomplete. "
                    f"Re-run `{WRITER_STAGE[spec.kind]}`."
                ) from None
            continue
        except Exception as exc:  # damaged array metadata (zarr.json): never a traceback from inside zarr
            raise StoreError(
                f"{where}: cannot read the array {array_spec.path!r} ({type(exc).__name__}: {exc}); the store is "
                f"damaged. Re-run `{WRITER_STAGE[spec.kind]}`."
            ) from None
        if not isinstance(array, zarr.Array):
            raise StoreError(f"{where}/{array_spec.path} should be an array but is a group.")
        _check_array(array, array_spec, f"{where}/{array_spec.path}", sizes)


def _check_array(array: ZArray, spec: ArraySpec, where: str, sizes: dict[str, tuple[int, str]]) -> None:
    if np.dtype(array.dtype) != np.dtype(spec.dtype):
        raise StoreError(f"{where} has dtype {array.dtype}, the contract says {spec.dtype}.")
    if len(array.shape) != len(spec.dims):
        raise StoreError(f"{where} has {len(array.shape)} dims {array.shape}, the contract says {spec.dims}.")
    names = tuple(getattr(array.metadata, "dimension_names", None) or ())
    if names != spec.dims:
        raise StoreError(f"{where} has dimension names {names}, the contract says {spec.dims}.")
    if spec.units is not None and array.attrs.get("units") != spec.units:
        raise StoreError(f"{where} has units {array.attrs.get('units')!r}, the contract says {spec.units!r}.")
    for dim, n in zip(spec.dims, array.shape, strict=True):
        fixed = fixed_size(dim)
        if fixed is not None:
            if n != fixed:
                raise StoreError(f"{where} has size {n} along '{dim}', which must be {fixed}.")
            continue
        seen = sizes.setdefault(dim, (n, spec.path))
        if seen[0] != n:
            raise StoreError(
                f"{where} has {n} along '{dim}' but {seen[1]!r} has {seen[0]}: the arrays of this group disagree "
                f"(a half-written or hand-edited store). Re-run the stage that wrote it."
            )


# ------------------------------------------------------------------------------------------ describing


def describe(store: Store) -> dict[str, Any]:
    """What ``croptrail info`` prints: kind, version, groups with sizes, arrays with layout, bytes on disk."""
    groups: dict[str, Any] = {}
    for name, group in store.groups.items():
        arrays: dict[str, dict[str, Any]] = {}
        for array_spec in store.spec.arrays:
            if array_spec.path not in group:
                continue
            array = array_at(group, array_spec.path)
            arrays[array_spec.path] = {
                "dims": list(getattr(array.metadata, "dimension_names", None) or ()),
                "shape": list(array.shape),
                "dtype": str(array.dtype),
                "chunks": list(array.chunks),
                "shards": list(array.shards) if array.shards else None,
                "units": array.attrs.get("units"),
            }
        first = next(iter(arrays.values()), None)
        leading = store.spec.arrays[0].dims[0]
        groups[name] = {
            "attrs": {k: group.attrs[k] for k in group.attrs if k in _SUMMARY_ATTRS},
            leading + "s": first["shape"][0] if first else 0,
            "arrays": arrays,
        }
    meta = store.provenance
    return {
        "path": store.path,
        "kind": store.kind,
        "version": store.version,
        "software": meta.get("software"),
        "created": meta.get("created"),
        "levels": list(store.spec.levels),
        "groups": groups,
        "size_bytes": size_on_disk(store.path),
    }


_SUMMARY_ATTRS = {"image_size", "class_names", "pose_source", "spacing", "delta_max", "seed", "length"}


def size_on_disk(path: str) -> int | None:
    """Bytes of the store's files; for a remote store, what its commit record counts."""
    if is_remote(path):
        commit = read_commit(path)
        return int(commit["bytes"]) if commit and isinstance(commit.get("bytes"), int) else None
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
