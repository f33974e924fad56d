"""Ctrl-C and SIGTERM in a croptrail command: clean up on the way out, say so in one line, exit 130 / 143.

:func:`guarded` wraps every command (``pipeline.app.friendly_errors``). In the command's main process it
turns SIGINT into ``KeyboardInterrupt`` and SIGTERM into :class:`Terminated` (a ``KeyboardInterrupt``, so no
``except Exception`` swallows it); the stage's ``with`` blocks then unwind: ``data_schema.storage.atomic`` removes
the temporary output and the lock, the executor stops its worker processes (``pipeline.executor``) without
waiting for their tasks. Once the command's blocks are left, what workers wrote into a removed temporary is
removed again (``data_schema.storage.atomic.sweep_abandoned``) and one line names what was removed and what was kept.

A second signal while that clean-up runs is ignored (the clean-up finishes first; ``kill -9`` still stops
everything, and the next run of the stage recovers). Worker processes ignore SIGINT (a terminal sends it to
the whole process group; the main process stops them) and die with their parent (Linux ``PR_SET_PDEATHSIG``),
so a killed command leaves no worker writing on. Notices of ``data_schema.storage.atomic`` (stale temporaries removed,
a stale lock taken over) are printed as ``note:`` lines on stderr.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from types import FrameType
from typing import Any

from rich.markup import escape

from data_schema.storage.atomic import AbortedWrite, sweep_abandoned, take_aborted
from pipeline.progress import stderr_console
from stages.runtime import exit_with

EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}
_PR_SET_PDEATHSIG = 1


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main process like Ctrl-C's ``KeyboardInterrupt``."""


class _State:
    main_pid: int | None = None
    received: int | None = None


def _handler(signum: int, frame: FrameType | None) -> None:
    if os.getpid() != _State.main_pid:  # a forked child (a DataLoader worker): as without this handler
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
        return
    if _State.received is not None:  # a second signal while cleaning up: let the clean-up finish
        return
    _State.received = signum
    if signum == signal.SIGTERM:
        raise Terminated
    raise KeyboardInterrupt


class _NoticeHandler(logging.Handler):
    """``data_schema.storage.atomic``'s notices as ``note:`` lines on stderr (above a progress display)."""

    def emit(self, record: logging.LogRecord) -> None:
        stderr_console.print(f"[yellow]note:[/] {escape(record.getMessage())}", highlight=False, soft_wrap=True)


def interrupted_line(signum: int, aborted: list[AbortedWrite]) -> str:
    """The one line an interrupted command prints."""
    name = signal.Signals(signum).name
    if not aborted:
        return f"interrupted ({name}): no output was being written, nothing to clean up"
    parts = [
        f"removed partial output {a.tmp} " + (f"(kept {a.dest} as it was)" if a.kept else f"({a.dest} was not written)")
        for a in aborted
    ]
    return f"interrupted ({name}): " + "; ".join(parts)


@contextmanager
def guarded() -> Iterator[None]:
    """Run one command with the signal handling and notices above; an interrupt ends it with exit 130/143."""
    if threading.current_thread() is not threading.main_thread():  # e.g. a command called from a thread
        yield
        return
    previous: dict[int, Any] = {int(sig): signal.getsignal(sig) for sig in EXIT_CODES}
    notices = _NoticeHandler()
    outputs = logging.getLogger("croptrail.outputs")
    outputs.addHandler(notices)
    outputs.propagate = False
    _State.main_pid, _State.received = os.getpid(), None
    interrupted = False
    for sig in EXIT_CODES:
        signal.signal(sig, _handler)
    try:
        yield
    except (KeyboardInterrupt, SystemExit) as exc:
        # Lightning turns a KeyboardInterrupt into sys.exit(1) after its own shutdown; a plain SystemExit passes
        if isinstance(exc, SystemExit) and _State.received is None:
            raise
        signum = _State.received or signal.SIGINT
        interrupted = True
        sweep_abandoned()
        stderr_console.print(escape(interrupted_line(signum, take_aborted())), highlight=False, soft_wrap=True)
        # SystemExit, not typer.Exit: it passes every `except Exception` (the CLI's bug handler) unchanged
        raise SystemExit(EXIT_CODES[signal.Signals(signum)]) from None
    finally:
        sweep_abandoned()
        take_aborted()
        for number, before in previous.items():
            if before is not None:  # exiting on an interrupt: a late signal must not break the exit
                signal.signal(number, signal.SIG_IGN if interrupted else before)
        _State.main_pid, _State.received = None, None
        outputs.removeHandler(notices)
        outputs.propagate = True


def quiet_worker(main_pid: int | None = None) -> None:
    """Initializer of the executor's worker processes: ignore Ctrl-C (the main process stops the workers) and
    die with the parent and with the command's main process ``main_pid`` (a forkserver worker's parent is the
    forkserver, which a ``kill -9`` of the command does not end), so that no worker writes on after its command
    was killed."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if main_pid is not None:
        exit_with(main_pid)
    if sys.platform.startswith("linux"):
        with suppress(OSError, AttributeError):  # no prctl: workers then finish their task after a kill -9
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
