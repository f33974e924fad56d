"""Finding and opening bags with rosbags, with errors that name the file and say what to do."""

from __future__ import annotations

import glob
import sqlite3
import struct
from collections.abc import Iterator, Sequence
from contextlib import closing, contextmanager
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

from stages.extract.errors import ExtractError

BAG_SUFFIXES = (".bag", ".mcap")


def _sqlite_errors() -> tuple[type[Exception], ...]:
    """rosbags reads sqlite3 bags through apsw when it is installed, else the standard library's sqlite3."""
    try:
        import apsw
    except ImportError:  # pragma: no cover - rosbags installs apsw
        return (sqlite3.Error,)
    return (sqlite3.Error, apsw.Error)


#: What reading a damaged bag raises, by what the reader libraries do on a truncated or corrupt record:
#: rosbags' reader and deserialiser errors (SerdeError: a message's bytes do not fit its type), the mcap
#: library's, sqlite's (``database disk image is malformed``), a record length that does not fit (OverflowError
#: from the MCAP storage, struct.error from a short header, MemoryError when a corrupt length is taken as an
#: allocation size), the chunk decompressors' (bz2: OSError, lz4: RuntimeError), and what rosbags lets through
#: from damaged records as they are: AssertionError (the ROS1 reader asserts a record's time against its index),
#: KeyError (a corrupt connection id or type name), ValueError (UnicodeDecodeError of a damaged string or
#: metadata.yaml). All seen on simulated bags with flipped, zeroed or cut bytes. Caught only around the reader's
#: own calls (:func:`open_bag`, :func:`read_messages`, :func:`deserialize`), so that the same exception types
#: raised by croptrail's code still surface as a traceback.
BAG_READ_ERRORS: tuple[type[Exception], ...] = (
    AnyReaderError,
    Ros1ReaderError,
    Ros2ReaderError,
    SerdeError,
    McapError,
    *_sqlite_errors(),
    struct.error,
    OverflowError,
    MemoryError,
    EOFError,
    OSError,
    RuntimeError,
    AssertionError,
    KeyError,
    ValueError,
)


def is_ros2_folder(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").exists()


def find_bags(inputs: Sequence[str], *, unique_names: bool = True) -> list[Path]:
    """Expand files, ROS2 bag folders, folders of bags and globs into a sorted list of bags; ``unique_names``: bags
    that would become one recording name are refused (extracting them; listing their topics does not care)."""
    found: list[Path] = []
    for item in inputs:
        matches = [Path(p) for p in sorted(glob.glob(item))] or [Path(item)]
        for path in matches:
            if not path.exists():
                raise ExtractError(f"input {item} does not exist; give bag files, ROS2 bag folders or folders of bags.")
            if path.is_file() or is_ros2_folder(path):
                found.append(path)
                continue
            inner = sorted(
                p
                for p in path.rglob("*")
                if (p.is_file() and p.suffix in BAG_SUFFIXES and not is_ros2_folder(p.parent)) or is_ros2_folder(p)
            )
            if not inner:
                raise ExtractError(f"folder {path} holds no bags (*.bag, *.mcap or ROS2 folders with metadata.yaml).")
            found.extend(inner)
    unique = sorted(dict.fromkeys(p.resolve() for p in found))
    names = [recording_name(p) for p in unique]
    duplicates = {n for n in names if names.count(n) > 1}
    if duplicates and unique_names:
        raise ExtractError(
            f"several inputs would become the same recording name {sorted(duplicates)}; rename the bags."
        )
    return unique


def bag_size(path: Path) -> int:
    """Bytes of a bag file or ROS2 bag folder (provenance: what a store was made from)."""
    return path.stat().st_size if path.is_file() else sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def recording_name(path: Path) -> str:
    """The raw.zarr group of a bag: its file or folder name without suffix."""
    return path.name.removesuffix(".bag").removesuffix(".mcap")


@contextmanager
def open_bag(path: Path) -> Iterator[AnyReader]:
    """AnyReader over one bag; a ROS2 typestore fills in types whose definitions the bag lacks."""
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except BAG_READ_ERRORS as exc:  # rosbags raises several reader errors, all meaning "cannot read this"
        undefined = types_without_definition(path)
        if undefined:  # rosbag2 (Iron and later) stores an empty definition for a type it could not find
            raise ExtractError(
                f"{path} stores no message definition for {', '.join(undefined)} (rosbag2 leaves it empty when the "
                "recording machine lacked the message package), and rosbags cannot open a ROS2 bag like that "
                f"({type(exc).__name__}: {exc}). Copy the bag without those topics (`ros2 bag convert` with an output "
                "`topics:` list) or re-record with the message package installed."
            ) from None
        raise ExtractError(
            f"{path} cannot be opened as a ROS bag ({type(exc).__name__}: {exc}). croptrail reads ROS1 .bag files, "
            "ROS2 bag folders (sqlite3 or MCAP) and .mcap files; check that the file is complete (a recording that "
            "was killed may lack its index: `rosbag reindex` repairs ROS1 bags)."
        ) from None
    try:
        yield reader
    finally:
        reader.close()


def types_without_definition(path: Path) -> list[str]:
    """Message types that a ROS2 bag stores with an empty definition; best effort, [] when unsure."""
    found: set[str] = set()
    for file in sorted(path.iterdir()) if path.is_dir() else [path]:
        try:
            if file.suffix == ".db3":
                with closing(sqlite3.connect(f"file:{file}?mode=ro", uri=True)) as db:
                    rows = db.execute(
                        "SELECT topic_type FROM message_definitions WHERE encoded_message_definition = ''"
                    )
                    found.update(str(row[0]) for row in rows)
            elif file.suffix == ".mcap":
                with file.open("rb") as stream:
                    summary = make_reader(stream).get_summary()
                # encoding '' with no data is "no schema", which rosbags reads; anything else empty it cannot
                found.update(s.name for s in (summary.schemas.values() if summary else ()) if not s.data and s.encoding)
        except BAG_READ_ERRORS:  # no such table, not an MCAP, unreadable: nothing to say about definitions
            continue
    return sorted(found)


def is_bz2_compressed(reader: AnyReader) -> bool:
    """ROS1 bags compressed with bz2 decompress ~100x slower than lz4 or none: worth a warning."""
    for bag in getattr(reader, "readers", []):
        for chunk in getattr(bag, "chunks", {}).values():
            if getattr(chunk.decompressor, "__module__", "") == "bz2":
                return True
    return False


def is_ros1(reader: AnyReader) -> bool:
    return bool(getattr(reader, "is2", None) is False)


def header_stamp_ns(raw: bytes | memoryview, ros1: bool, deserialize: Any) -> int:
    """The header stamp of a message that starts with std_msgs/Header, without decoding its payload.

    ROS1 serialises ``seq, sec, nsec`` little-endian at offset 0; CDR puts a 4-byte encapsulation header
    before ``sec, nanosec``. Reading these 8 bytes lets the index pass skip megabytes of pixels. Big-endian
    CDR (never seen from ROS 2 on x86/ARM) falls back to full deserialisation.
    """
    if ros1:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    elif bytes(raw[:2]) == b"\x00\x01":
        sec, nsec = struct.unpack_from("<iI", raw, 4)
    else:
        msg = deserialize(raw)
        sec, nsec = msg.header.stamp.sec, msg.header.stamp.nanosec
    return int(sec) * 1_000_000_000 + int(nsec)


def read_failed(path: Path, exc: Exception) -> ExtractError:
    """The error for a bag whose reading failed part-way (the bag opened, a later record did not read)."""
    return ExtractError(
        f"{path}: reading failed part-way ({type(exc).__name__}: {exc}). The bag may be truncated or hold message "
        "types without definitions; re-record or repair it (`rosbag reindex`), or restrict extract.topics."
    )


def read_messages(reader: AnyReader, connections: Sequence[Any], path: Path) -> Iterator[tuple[Any, int, bytes]]:
    """``reader.messages(connections=...)``, with a damaged record reported as :func:`read_failed`.

    Only the reader's own advance is guarded: what the caller does with each message runs outside it.
    """
    messages = reader.messages(connections=connections)
    while True:
        try:
            item = next(messages)
        except StopIteration:
            return
        except BAG_READ_ERRORS as exc:
            raise read_failed(path, exc) from None
        yield item


def deserialize(reader: AnyReader, raw: bytes, msgtype: str, path: Path) -> Any:
    """``reader.deserialize``, with a corrupt payload reported as :func:`read_failed`."""
    try:
        return reader.deserialize(raw, msgtype)
    except BAG_READ_ERRORS as exc:
        raise read_failed(path, exc) from None


def read_header_stamp_ns(reader: AnyReader, raw: bytes, msgtype: str, ros1: bool, path: Path) -> int:
    """:func:`header_stamp_ns` of one raw message; a record too short for a header is :func:`read_failed`."""
    try:
        return header_stamp_ns(raw, ros1, lambda r: reader.deserialize(r, msgtype))
    except BAG_READ_ERRORS as exc:
        raise read_failed(path, exc) from None
