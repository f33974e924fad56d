"""All-or-nothing outputs: the one way croptrail replaces a store, a folder of bags, a report or a file.

**Temporaries.** Every output ``X`` is built under a temporary sibling ``.X.tmp-<8 hex>`` (same folder, so
the final rename stays on one file system) and moved over ``X`` only when the writer finished without an
error. Beside each temporary lies its *writer marker* ``.X.tmp-<hex>.writer.json`` (pid, host, start time,
the process's start tick against pid reuse, command). The marker is created before the temporary and
removed after it, and never lies inside it, so no reader (zarr, ``open_store``, ``croptrail info``) can see
it and a finished output is byte for byte what the writer wrote.

**Lock.** The whole write holds ``.X.lock`` (a POSIX record lock, ``fcntl.lockf``; the file holds the
holder's marker), taken before anything else is created and removed when the write ends, on success and
failure. A second writer of ``X`` gets :class:`~data_schema.errors.OutputLockedError` naming the holder. The
kernel releases the lock when its process dies, and a POSIX lock (unlike ``flock``) is not inherited by
``fork`` children (a ``multiprocessing`` manager or a forked worker outliving a killed main process), so a
lock file that can be locked is stale: it is taken over with a notice. A lock written on another host is
never taken over (its lock may not reach this host). Within one process, the lock file must not be opened
and closed by anything else (closing any descriptor of it drops a POSIX lock).

**Recovery.** With the lock held, before the new temporary is made:

- if ``X`` is missing and a ``.X.old-<hex>`` exists (a run stopped between moving the old output aside and
  moving the new one in), the newest ``.old-`` is renamed back to ``X``;
- every other ``.X.tmp-*`` / ``.X.old-*`` is removed when it is abandoned: its marker names a process on
  this host that is no longer running; or it has no marker and either the lock was taken over from a dead
  holder or it is older than :data:`STALE_UNMARKED_S` (a writer of an older croptrail). A temporary whose
  marker names a running process, or another host, is kept. ``.old-`` siblings while ``X`` exists, and
  every ``.X.del-*`` (an old output renamed for its delete, which a kill cut short: never restored), are
  left-overs of an interrupted delete and removed.

Each thing cleaned or kept is one ``logging`` warning on the ``croptrail.outputs`` logger (the CLI prints
them as ``note:`` lines on stderr).

**Replacing.** :func:`replace_directory` renames the old output aside, the new one in, then deletes the
old: at every instant ``X`` is complete (old or new), except between the two renames, where a crash leaves
``.X.old-`` that the next write restores. SIGINT/SIGTERM arriving during the renames or the clean-up of a
failed write are held and delivered right after (:func:`signals_deferred`), so a second Ctrl-C cannot
leave half a temporary. A write that fails with ENOSPC/EDQUOT raises :class:`~data_schema.errors.DiskFullError`.

**Interrupted runs.** A write left by an exception that is not an ``Exception`` (Ctrl-C, SIGTERM turned
into an exception by the CLI) is recorded: :func:`take_aborted` lists them for the CLI's one-line notice.
Worker processes or threads may still write into a removed temporary after the block ended;
:func:`sweep_abandoned` (the CLI calls it once the workers stopped; also at interpreter exit) removes it
again.
"""

from __future__ import annotations

import atexit
import errno
import fcntl
import json
import logging
import os
import re
import shutil
import signal
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from types import FrameType
from typing import Any

from data_schema.errors import DiskFullError, OutputLockedError

log = logging.getLogger("croptrail.outputs")

#: A temporary without a writer marker counts as abandoned only when older than this (seconds), unless the
#: output's lock was taken over from a dead holder (which proves its writer died).
STALE_UNMARKED_S = 600.0
MARKER_SUFFIX = ".writer.json"
LOCK_SUFFIX = ".lock"
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


# --------------------------------------------------------------------------------------------- writers


def _process_start(pid: int) -> int | None:
    """The start time of ``pid`` in clock ticks since boot (Linux ``/proc``), None where unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return int(stat.rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


@dataclass(frozen=True)
class Writer:
    """Who writes an output: the content of a writer marker and of a lock file."""

    pid: int
    host: str
    started: str
    command: str
    pid_start: int | None = None

    @classmethod
    def this_process(cls) -> Writer:
        return cls(
            pid=os.getpid(),
            host=socket.gethostname(),
            started=datetime.now(UTC).isoformat(timespec="seconds"),
            command=" ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv and sys.argv[0] else "python",
            pid_start=_process_start(os.getpid()),
        )

    @classmethod
    def parse(cls, text: str | bytes) -> Writer | None:
        """The writer a marker or lock names; None for an empty or unreadable one."""
        try:
            data = json.loads(text)
            return cls(
                pid=int(data["pid"]),
                host=str(data["host"]),
                started=str(data.get("started", "?")),
                command=str(data.get("command", "?")),
                pid_start=None if data.get("pid_start") is None else int(data["pid_start"]),
            )
        except (ValueError, TypeError, KeyError):
            return None

    @classmethod
    def read(cls, path: Path) -> Writer | None:
        try:
            return cls.parse(path.read_bytes())
        except OSError:
            return None

    def to_json(self) -> str:
        return json.dumps(asdict(self)) + "\n"

    def alive(self) -> bool | None:
        """Whether the process still runs: None when it ran on another host (this one cannot tell)."""
        if self.host != socket.gethostname():
            return None
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # it exists, under another user
            pass
        start = _process_start(self.pid)
        return not (self.pid_start is not None and start is not None and start != self.pid_start)  # pid reused

    def describe(self) -> str:
        return f"pid {self.pid} on {self.host} (`{self.command}`, since {self.started})"


# --------------------------------------------------------------------------------------------- signals


@contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT/SIGTERM for the block (renames, clean-up) and deliver the first one held right after it.

    Only the main thread can set signal handlers; elsewhere the block runs unguarded.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []

    def hold(signum: int, frame: FrameType | None) -> None:
        held.append(signum)

    previous: dict[int, Any] = {}
    for sig in (int(signal.SIGINT), int(signal.SIGTERM)):
        handler = signal.getsignal(sig)
        if handler is None:  # installed outside Python: cannot be put back
            continue
        previous[sig] = handler
        signal.signal(sig, hold)
    try:
        yield
    finally:
        for number, before in previous.items():
            signal.signal(number, before)
        if held:
            handler = previous[held[0]]
            if callable(handler):
                handler(held[0], None)  # e.g. raises KeyboardInterrupt, now that the renames are done
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), held[0])


# --------------------------------------------------------------------------------------------- the lock


def lock_path(dest: str | os.PathLike[str]) -> Path:
    """The lock file of an output: ``.X.lock`` beside ``X``."""
    path = Path(dest)
    return path.with_name(f".{path.name}{LOCK_SUFFIX}")


#: Lock files this process holds: POSIX locks do not conflict within one process, this set does.
_LOCKED_HERE: set[str] = set()


@dataclass
class _Held:
    path: Path
    fd: int
    #: the dead holder of a stale lock that was taken over, else None
    previous: Writer | None


def _same_file(fd: int, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _holder(fd: int) -> Writer | None:
    """The holder a locked lock file names; it writes itself right after locking, so wait a moment for it."""
    for _ in range(20):
        writer = Writer.parse(os.pread(fd, 65536, 0))
        if writer is not None:
            return writer
        time.sleep(0.01)
    return None


def _acquire(dest: Path) -> _Held:
    path = lock_path(dest)
    for _ in range(50):  # retried only while other runs remove the file between our open and lock
        if os.path.realpath(path) in _LOCKED_HERE:
            raise OutputLockedError(
                f"{dest} is already being written by this process (it holds {path}): an output cannot be written "
                "twice at once. This is a croptrail bug; please report it."
            )
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except (BlockingIOError, PermissionError):  # EAGAIN / EACCES: another process holds it
            holder = _holder(fd)
            os.close(fd)
            who = holder.describe() if holder else "another process (its lock file names none)"
            raise OutputLockedError(
                f"{dest} is being written by another croptrail run: {who} holds the lock {path}. Wait for that "
                "run to finish (or stop it), or write to another output path."
            ) from None
        except OSError as exc:  # a file system without locks: write without exclusion rather than not at all
            log.debug("no lock for %s: %s", dest, exc)
        if not _same_file(fd, path):  # the file was removed (a run ended) between our open and our lock
            os.close(fd)
            continue
        previous = Writer.parse(os.pread(fd, 65536, 0))
        if previous is not None and previous.alive() is None:
            os.close(fd)
            raise OutputLockedError(
                f"{dest} is locked by a croptrail run on another host: {previous.describe()} wrote {path}, and "
                f"this host cannot tell whether it still runs. If no croptrail runs on {previous.host} any more, "
                f"remove {path} and run again."
            )
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, Writer.this_process().to_json().encode(), 0)
        except OSError as exc:
            _release(_Held(path, fd, None))
            if exc.errno in _NO_SPACE:
                raise _disk_full(dest, None, exc) from exc
            raise
        _LOCKED_HERE.add(os.path.realpath(path))
        if previous is not None:
            log.warning("took over the stale lock %s of %s: that run is no longer running", path, previous.describe())
        return _Held(path, fd, previous)
    raise OutputLockedError(f"could not take the lock {path} of {dest}: other runs keep taking it. Run again.")


def _release(held: _Held) -> None:
    _LOCKED_HERE.discard(os.path.realpath(held.path))
    try:
        if _same_file(held.fd, held.path):
            held.path.unlink(missing_ok=True)
    finally:
        os.close(held.fd)


@contextmanager
def output_lock(dest: str | os.PathLike[str]) -> Iterator[Writer | None]:
    """Hold ``dest``'s lock (``.X.lock``) for the block; yields the dead holder of a stale lock taken over.

    For an output written in place (not through :func:`atomic_directory`, which takes the lock itself).
    Raises :class:`~data_schema.errors.OutputLockedError` when another run holds it.
    """
    path = Path(dest)
    path.parent.mkdir(parents=True, exist_ok=True)
    held = _acquire(path)
    try:
        yield held.previous
    finally:
        with signals_deferred():
            _release(held)


# --------------------------------------------------------------------------------------------- recovery

#: Temporaries this process is writing now (recovery never touches them).
_ACTIVE: set[Path] = set()
#: Temporaries this process removed after a failure: removed again by :func:`sweep_abandoned`.
_ABANDONED: set[Path] = set()


@dataclass(frozen=True)
class AbortedWrite:
    """A write that an interrupt (not an error) stopped: its temporary is removed, ``dest`` kept as it was."""

    #: a path, or the URL of a remote store (``data_schema.storage.remote``)
    dest: Path | str
    tmp: Path | str
    #: whether ``dest`` existed (and so was kept as it was)
    kept: bool


_ABORTED: list[AbortedWrite] = []


def record_aborted(write: AbortedWrite) -> None:
    """Note a write an interrupt stopped (``data_schema.storage.remote`` records its own here) for the CLI's notice."""
    _ABORTED.append(write)


#: Outputs committed in this process since :func:`forget_committed` (the CLI's "what was written" on an error).
_COMMITTED: list[str] = []


def record_committed(dest: Path | str) -> None:
    """Note an output that was committed (``data_schema.storage.remote`` records its stores here too)."""
    _COMMITTED.append(str(dest))


def forget_committed() -> None:
    """Start a new count of committed outputs (the CLI calls it as each command starts)."""
    _COMMITTED.clear()


def committed_outputs() -> list[str]:
    """The outputs committed since :func:`forget_committed`: on an error, the only ones the command changed.

    This is where croptrail's "nothing was written" guarantee lives: every output goes through :func:`_write` (or
    ``remote.atomic_prefix``), which either commits it whole or removes its temporary, so a command that fails with
    this list empty left every output as it was, and its error says so once (``pipeline.app.friendly_errors``).
    """
    return list(_COMMITTED)


#: Further sweeps :func:`sweep_abandoned` runs (``data_schema.storage.remote`` removes its failed prefixes again).
_SWEEPERS: list[Callable[[], None]] = []


def register_sweeper(sweep: Callable[[], None]) -> None:
    _SWEEPERS.append(sweep)


def take_aborted() -> list[AbortedWrite]:
    """The writes interrupted in this process since the last call (the CLI's one-line notice)."""
    done = list(_ABORTED)
    _ABORTED.clear()
    return done


def _marker(tmp: Path) -> Path:
    return tmp.with_name(tmp.name + MARKER_SUFFIX)


def _size(path: Path) -> int:
    if path.is_file() or path.is_symlink():
        return path.lstat().st_size
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            with suppress(OSError):  # removed meanwhile
                total += os.lstat(os.path.join(root, name)).st_size
    return total


def human_size(n: int) -> str:
    size = float(n)
    for unit in ("B", "kB", "MB", "GB"):
        if size < 1000 or unit == "GB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1000
    return f"{size:.1f} TB"  # pragma: no cover - the loop returns


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _siblings(dest: Path) -> tuple[list[Path], list[Path], list[Path]]:
    """(temporaries, old outputs, markers) of ``dest`` in its folder; a ``.del-`` (an old output whose delete
    began) counts as an old output that is never restored."""
    pattern = re.compile(rf"^\.{re.escape(dest.name)}\.(tmp|old|del)-[0-9a-f]{{8}}({re.escape(MARKER_SUFFIX)})?$")
    tmps: list[Path] = []
    olds: list[Path] = []
    markers: list[Path] = []
    try:
        names = sorted(os.listdir(dest.parent))
    except FileNotFoundError:
        return tmps, olds, markers
    for name in names:
        match = pattern.match(name)
        if match is None:
            continue
        path = dest.parent / name
        (markers if match.group(2) else tmps if match.group(1) == "tmp" else olds).append(path)
    return tmps, olds, markers


def _restorable(old: Path) -> bool:
    return ".old-" in old.name


def recover(dest: str | os.PathLike[str], *, stale_lock: bool = False) -> list[str]:
    """Restore a missing ``dest`` from its ``.old-`` and remove its abandoned temporaries (module docstring).

    Call it only while holding ``dest``'s lock (:func:`atomic_directory` and :func:`atomic_file` do);
    ``stale_lock``: the lock was taken over from a dead holder. Returns the notices (also logged).
    """
    path = Path(dest)
    notes: list[str] = []
    tmps, olds, markers = _siblings(path)
    restorable = [old for old in olds if _restorable(old)]
    if restorable and not os.path.lexists(path):
        newest = max(restorable, key=lambda p: p.stat().st_mtime)
        os.replace(newest, path)
        olds.remove(newest)
        notes.append(
            f"restored {path} from {newest.name}: a run stopped between moving the old output aside and the new one in"
        )
    for old in olds:  # dest exists (or only .del- remain): left-overs of a delete that did not finish
        size = _size(old)
        _remove(old)
        notes.append(f"removed {old} ({human_size(size)}), the remains of an old output whose delete was interrupted")
    for tmp in tmps:
        if tmp in _ACTIVE:
            continue
        marker = _marker(tmp)
        writer = Writer.read(marker) if marker.exists() else None
        if writer is not None:
            alive = writer.alive()
            if alive is None:
                notes.append(f"kept {tmp}: it is being written (or was left) by {writer.describe()}, another host")
                continue
            if alive and writer.pid != os.getpid():
                notes.append(f"kept {tmp}: its writer {writer.describe()} is still running")
                continue
            why = f"by {writer.describe()}, which is no longer running"
        elif stale_lock:
            why = "by a run that died holding the output's lock"
        else:
            age = time.time() - tmp.lstat().st_mtime
            if age < STALE_UNMARKED_S:
                notes.append(
                    f"kept {tmp}: it has no writer marker and is only {age:.0f} s old (removed once older than "
                    f"{STALE_UNMARKED_S:.0f} s)"
                )
                continue
            why = f"without a writer marker, {age / 60:.0f} min ago"
        size = _size(tmp)
        _remove(tmp)
        marker.unlink(missing_ok=True)
        notes.append(f"removed {tmp} ({human_size(size)}), a partial output left {why}")
    for marker in markers:  # a marker whose temporary is gone: its writer stopped between the two removals
        tmp = marker.with_name(marker.name[: -len(MARKER_SUFFIX)])
        writer = Writer.read(marker)
        if not os.path.lexists(tmp) and tmp not in _ACTIVE and (writer is None or writer.alive() is False):
            marker.unlink(missing_ok=True)
    for note in notes:
        log.warning(note)
    return notes


def _new_temporary(dest: Path, *, directory: bool) -> Path:
    tmp = dest.with_name(f".{dest.name}.tmp-{uuid.uuid4().hex[:8]}")
    _ACTIVE.add(tmp)
    _marker(tmp).write_text(Writer.this_process().to_json())  # before the temporary: it is never unmarked
    if directory:
        try:
            tmp.mkdir()
        except OSError:
            _marker(tmp).unlink(missing_ok=True)
            raise
    return tmp


def _discard(tmp: Path) -> None:
    """Remove a temporary (and then its marker); remembered for :func:`sweep_abandoned`."""
    if os.path.lexists(tmp):
        _ABANDONED.add(tmp)
        _remove(tmp)
    _marker(tmp).unlink(missing_ok=True)
    _ACTIVE.discard(tmp)


def sweep_abandoned() -> list[Path]:
    """Remove again the temporaries of failed writes that workers wrote into after their removal.

    Call it once the workers stopped (the CLI does, after the stage's executor closed). Returns those that
    had to be removed again.
    """
    again = []
    for sweep in _SWEEPERS:
        sweep()
    for tmp in sorted(_ABANDONED):
        if os.path.lexists(tmp) and tmp not in _ACTIVE:
            _remove(tmp)
            again.append(tmp)
        _marker(tmp).unlink(missing_ok=True)
    _ABANDONED.clear()
    return again


atexit.register(sweep_abandoned)  # atexit runs after the interpreter joined the writer threads


def _disk_full(dest: Path, tmp: Path | None, exc: OSError) -> DiskFullError:
    try:
        usage = shutil.disk_usage(dest.parent)
        free = f"{human_size(usage.free)} free of {human_size(usage.total)}"
    except OSError:
        free = "free space unknown"
    where = f" (in its temporary {tmp.name})" if tmp is not None else ""
    state = "is as it was" if os.path.lexists(dest) else "was not written"
    return DiskFullError(
        f"no space left on device while writing {dest}{where}: {exc.strerror or exc}; {free} on {dest.parent}. "
        f"The partial output was removed and {dest} {state}. Free some space (or write to another disk), "
        "then run again."
    )


@contextmanager
def _write(
    dest: Path, *, directory: bool, refuse: Callable[[Path], None] | None, commit: Callable[[Path, Path], None]
) -> Iterator[Path]:
    """Lock, recover, make the temporary, yield it; commit it on success, remove it otherwise; unlock."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    held = _acquire(dest)
    tmp: Path | None = None
    interrupted = committed = False
    try:
        if recover(dest, stale_lock=held.previous is not None) and refuse is not None:
            refuse(dest)  # a restored .old- is an output like any other
        try:
            with signals_deferred():  # the marker and its temporary exist together or not at all when a signal comes
                tmp = _new_temporary(dest, directory=directory)
            yield tmp
            with signals_deferred():
                commit(tmp, dest)
                committed = True  # a signal held during the commit arrives on leaving this block: X is the new one
                record_committed(dest)
                _marker(tmp).unlink(missing_ok=True)
                _ACTIVE.discard(tmp)
        except OSError as exc:
            if exc.errno in _NO_SPACE:
                if tmp is not None:
                    with signals_deferred():
                        _discard(tmp)
                raise _disk_full(dest, tmp, exc) from exc
            raise
        except Exception:
            raise
        except BaseException:  # Ctrl-C, SIGTERM, SystemExit: recorded for the CLI's notice
            interrupted = not isinstance(sys.exc_info()[1], GeneratorExit)
            raise
    finally:
        with signals_deferred():
            if tmp is not None:
                kept = os.path.lexists(dest)
                _discard(tmp)
                if interrupted and not committed:
                    _ABORTED.append(AbortedWrite(dest, tmp, kept))
            _release(held)


# --------------------------------------------------------------------------------------------- the API


@contextmanager
def atomic_directory(dest: str | os.PathLike[str], *, refuse: Callable[[Path], None] | None = None) -> Iterator[Path]:
    """Yield an empty temporary sibling of ``dest`` to write into; on success it replaces ``dest``.

    ``refuse`` is called with ``dest`` before anything is created: it raises the caller's own error
    when ``dest`` must not be replaced (a path that is not an earlier output of the same kind), so a
    typo cannot delete a user's folder. When the block raises, the temporary is removed and ``dest``
    is left as it was. The parent folder is created when missing. ``dest``'s lock is held throughout,
    and abandoned temporaries of earlier runs are recovered first (module docstring).
    """
    path = Path(dest)
    if refuse is not None:
        refuse(path)
    with _write(path, directory=True, refuse=refuse, commit=replace_directory) as tmp:
        yield tmp


def replace_directory(tmp: Path, dest: Path) -> None:
    """Move a finished directory over ``dest``: the old one is renamed aside first and deleted last, so
    at every instant ``dest`` is either the complete old output or the complete new one, except between
    the two renames, where a crash leaves ``.<name>.old-<hex>`` that the next write of ``dest`` restores."""
    hex8 = uuid.uuid4().hex[:8]
    old = dest.with_name(f".{dest.name}.old-{hex8}")
    if os.path.lexists(dest):
        os.replace(dest, old)
    os.replace(tmp, dest)
    if os.path.lexists(old):
        # renamed before the delete: a delete cut short (kill -9) must never be restored as the output
        doomed = dest.with_name(f".{dest.name}.del-{hex8}")
        os.replace(old, doomed)
        shutil.rmtree(doomed, ignore_errors=True)


@contextmanager
def atomic_file(dest: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a hidden temporary sibling path of ``dest`` (``.<name>.tmp-<random>``, not yet created) to write one
    file into (a binary file written by another library: an MCAP, a video); on success it is renamed over ``dest``.
    When the block raises, the temporary is removed and ``dest`` is left as it was. The parent folder is created
    when missing; the lock and recovery are :func:`atomic_directory`'s."""
    with _write(Path(dest), directory=False, refuse=None, commit=os.replace) as tmp:
        yield tmp


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write one text file all or nothing: to a hidden temporary beside it, then renamed over it."""
    with atomic_file(path) as tmp:
        tmp.write_text(text)
