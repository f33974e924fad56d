"""data_schema.storage.atomic: the one all-or-nothing replace of stores, bag folders and report folders, its writer
markers, the output lock and the recovery of what killed runs left."""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from data_schema.errors import OutputLockedError
from data_schema.storage.atomic import (
    STALE_UNMARKED_S,
    Writer,
    atomic_directory,
    atomic_file,
    atomic_write_text,
    lock_path,
    output_lock,
    recover,
    replace_directory,
    signals_deferred,
    take_aborted,
)


class Refused(Exception):
    """A caller's own error, raised by its ``refuse`` check."""


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name or ".old-" in p.name)


def _old_output(tmp_path: Path) -> Path:
    dest = tmp_path / "out"
    dest.mkdir()
    (dest / "old.txt").write_text("old")
    return dest


def test_success_replaces_the_old_output_whole(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    with atomic_directory(dest) as tmp:
        assert tmp.parent == dest.parent and tmp.name.startswith(".out.tmp-")  # a hidden sibling: one rename
        assert tmp.is_dir() and not any(tmp.iterdir())
        assert (dest / "old.txt").read_text() == "old"  # untouched while the new output is written
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in dest.iterdir()) == ["new.txt"]  # nothing of the old output is kept
    assert _leftovers(tmp_path) == []


def test_a_missing_destination_and_its_parents_are_created(tmp_path: Path) -> None:
    dest = tmp_path / "a" / "b" / "report"
    with atomic_directory(dest) as tmp:
        (tmp / "x.json").write_text("{}")
    assert (dest / "x.json").read_text() == "{}"
    assert _leftovers(dest.parent) == []


def test_an_exception_leaves_the_old_output_and_no_temporary(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    with pytest.raises(RuntimeError, match="half written"), atomic_directory(dest) as tmp:
        (tmp / "new.txt").write_text("partial")
        raise RuntimeError("half written")
    assert sorted(p.name for p in dest.iterdir()) == ["old.txt"]
    assert (dest / "old.txt").read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_an_exception_with_no_earlier_output_leaves_nothing(tmp_path: Path) -> None:
    dest = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt), atomic_directory(dest) as tmp:
        (tmp / "new.txt").write_text("partial")
        raise KeyboardInterrupt  # not only Exception: an interrupted run cleans up too
    assert list(tmp_path.iterdir()) == []


def test_refusal_runs_first_and_touches_nothing(tmp_path: Path) -> None:
    dest = tmp_path / "parent" / "mine"
    seen: list[Path] = []

    def refuse(path: Path) -> None:
        seen.append(path)
        raise Refused(f"refusing to replace {path}")

    with pytest.raises(Refused, match="refusing to replace"), atomic_directory(str(dest), refuse=refuse):
        pytest.fail("the block must not run when refused")
    assert seen == [dest]  # called with the destination as a Path
    assert list(tmp_path.iterdir()) == []  # not even the parent folder was created


def test_a_refuse_check_that_passes_lets_the_write_happen(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    with atomic_directory(dest, refuse=lambda path: None) as tmp:
        (tmp / "new.txt").write_text("new")
    assert (dest / "new.txt").read_text() == "new" and not (dest / "old.txt").exists()


def test_replace_directory_moves_a_finished_folder_over_another(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    new = tmp_path / "staged"
    new.mkdir()
    (new / "new.txt").write_text("new")
    replace_directory(new, dest)
    assert not new.exists() and sorted(p.name for p in dest.iterdir()) == ["new.txt"]
    assert _leftovers(tmp_path) == []


def test_atomic_write_text_replaces_a_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "metrics.json"
    path.write_text("old")
    atomic_write_text(path, "new\n")
    assert path.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


# ------------------------------------------------------------------------------------------------------
# writer markers, the output lock, recovery of abandoned temporaries
# ------------------------------------------------------------------------------------------------------


def _dead_pid() -> int:
    """The pid of a process that has exited (not reused this soon on a machine that is not starved of pids)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _abandoned(dest: Path, hexid: str, writer: Writer | None) -> Path:
    """A temporary of ``dest`` as a killed writer leaves it: a folder with content and (when given) its marker."""
    tmp = dest.with_name(f".{dest.name}.tmp-{hexid}")
    tmp.mkdir()
    (tmp / "half.bin").write_bytes(b"x" * 1000)
    if writer is not None:
        tmp.with_name(tmp.name + ".writer.json").write_text(writer.to_json())
    return tmp


def _writer(pid: int, host: str | None = None) -> Writer:
    me = Writer.this_process()
    return Writer(pid=pid, host=host or me.host, started=me.started, command="croptrail extract", pid_start=None)


def test_a_write_holds_the_lock_and_a_marker_that_never_reach_the_output(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    with atomic_directory(dest) as tmp:
        marker = Writer.read(tmp.with_name(tmp.name + ".writer.json"))
        holder = Writer.read(lock_path(dest))
        assert marker is not None and marker.pid == os.getpid() and marker.alive()
        assert holder is not None and holder.pid == os.getpid()
        assert not any(tmp.iterdir())  # the marker lies beside the temporary, not in it
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no lock, no marker, no temporary
    assert sorted(p.name for p in dest.iterdir()) == ["new.txt"]


def test_the_next_write_removes_a_dead_writers_temporary_and_says_so(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    dest = _old_output(tmp_path)
    dead = _abandoned(dest, "0badc0de", _writer(_dead_pid()))
    young_unmarked = _abandoned(dest, "0000beef", None)
    old_unmarked = _abandoned(dest, "0000dead", None)
    past = time.time() - STALE_UNMARKED_S - 60
    os.utime(old_unmarked, (past, past))
    with caplog.at_level(logging.WARNING, logger="croptrail.outputs"), atomic_directory(dest) as tmp:
        (tmp / "new.txt").write_text("new")
    assert not dead.exists() and not dead.with_name(dead.name + ".writer.json").exists()
    assert not old_unmarked.exists()
    assert young_unmarked.exists()  # could be a writer of an older croptrail, still running
    messages = [r.getMessage() for r in caplog.records]
    assert any(str(dead) in m and "no longer running" in m and "1.0 kB" in m for m in messages), messages
    assert any(str(young_unmarked) in m and m.startswith("kept") for m in messages), messages


def test_a_live_or_remote_writers_temporary_is_kept(tmp_path: Path) -> None:
    dest = tmp_path / "out"
    live = _abandoned(dest, "11111111", _writer(os.getppid()))  # pytest's parent runs as long as the test
    remote = _abandoned(dest, "22222222", _writer(_dead_pid(), host="another-host"))
    notes = recover(dest)
    assert live.exists() and remote.exists()
    assert any("still running" in n for n in notes) and any("another host" in n for n in notes)


def test_a_missing_output_is_restored_from_its_old_copy(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    dest = _old_output(tmp_path)
    old = tmp_path / ".out.old-0a1b2c3d"
    os.replace(dest, old)  # a crash between replace_directory's two renames
    with caplog.at_level(logging.WARNING, logger="croptrail.outputs"):
        notes = recover(dest)
    assert (dest / "old.txt").read_text() == "old" and not old.exists()
    assert len(notes) == 1 and "restored" in notes[0] and caplog.records[0].getMessage() == notes[0]
    # with the output present, an .old- is the remains of an interrupted delete
    partial = tmp_path / ".out.old-4e5f6a7b"
    partial.mkdir()
    with atomic_directory(dest) as tmp:
        (tmp / "new.txt").write_text("new")
    assert not partial.exists() and (dest / "new.txt").exists()


def test_an_old_output_whose_delete_began_is_never_restored(tmp_path: Path) -> None:
    """replace_directory renames the old output to .del- before deleting it: a kill -9 during that delete leaves
    a partial tree that must not come back as the output (even when the user then removed the output)."""
    dest = _old_output(tmp_path)
    with atomic_directory(dest) as tmp:
        (tmp / "new.txt").write_text("new")
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".out.")] == []  # nothing left by a full delete
    doomed = tmp_path / ".out.del-0a1b2c3d"
    doomed.mkdir()
    (doomed / "half.txt").write_text("half of an old store")
    shutil.rmtree(dest)  # the user removed the output
    notes = recover(dest)
    assert not dest.exists() and not doomed.exists()
    assert len(notes) == 1 and "removed" in notes[0] and "restored" not in notes[0]


def test_a_stale_lock_is_taken_over_with_a_notice(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    dest = _old_output(tmp_path)
    lock_path(dest).write_text(_writer(_dead_pid()).to_json())  # its holder died: no flock on it any more
    unmarked = _abandoned(dest, "33333333", None)  # young, but the dead holder proves its writer died
    with caplog.at_level(logging.WARNING, logger="croptrail.outputs"), atomic_file(dest / "x.txt") as tmp:
        tmp.write_text("x")
    with caplog.at_level(logging.WARNING, logger="croptrail.outputs"), atomic_directory(dest) as tmp:
        (tmp / "new.txt").write_text("new")
    messages = [r.getMessage() for r in caplog.records]
    assert any("took over the stale lock" in m and "croptrail extract" in m for m in messages), messages
    assert not unmarked.exists() and not lock_path(dest).exists()


def test_a_second_writer_is_refused_while_a_live_one_holds_the_lock(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from data_schema.storage.atomic import atomic_directory\n"
            "with atomic_directory(sys.argv[1]) as tmp:\n"
            "    (tmp / 'new.txt').write_text('new'); print('ready', flush=True); time.sleep(60)\n",
            str(dest),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "ready"
        before = sorted(p.name for p in tmp_path.iterdir())
        with pytest.raises(OutputLockedError) as caught, atomic_directory(dest):
            pytest.fail("the block must not run while another run holds the lock")
        message = str(caught.value)
        assert f"pid {holder.pid}" in message and str(lock_path(dest)) in message and "Wait" in message
        assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing created, nothing removed
        holder.kill()  # kill -9: lock file, temporary and marker stay behind
        holder.wait()
        assert len(_leftovers(tmp_path)) == 2 and lock_path(dest).exists()
        with atomic_directory(dest) as tmp:  # the next write takes over and cleans up
            (tmp / "mine.txt").write_text("mine")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
        assert sorted(p.name for p in dest.iterdir()) == ["mine.txt"]
    finally:
        holder.kill()
        holder.wait()


def test_a_lock_of_another_host_is_not_taken_over(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    lock_path(dest).write_text(_writer(4242, host="another-host").to_json())
    with pytest.raises(OutputLockedError, match="another host.*no croptrail runs on another-host"), output_lock(dest):
        pytest.fail("must not be taken")
    assert lock_path(dest).exists() and (dest / "old.txt").exists()


def test_signals_during_a_commit_are_delivered_after_it(tmp_path: Path) -> None:
    # Python's own Ctrl-C handler: a run started in the background by a non-interactive shell inherits SIGINT
    # ignored, and then no KeyboardInterrupt could be delivered at all
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        dest = _old_output(tmp_path)
        new = tmp_path / "staged"
        new.mkdir()
        (new / "new.txt").write_text("new")
        done: list[str] = []
        with pytest.raises(KeyboardInterrupt), signals_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # without the deferral, KeyboardInterrupt would be raised here
            replace_directory(new, dest)
            done.append("renamed")
    finally:
        signal.signal(signal.SIGINT, previous)
    assert done == ["renamed"] and (dest / "new.txt").exists() and _leftovers(tmp_path) == []


def test_an_interrupted_write_is_recorded_for_the_clis_notice(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    take_aborted()
    with pytest.raises(RuntimeError), atomic_directory(dest):
        raise RuntimeError("an error, not an interrupt")
    assert take_aborted() == []
    with pytest.raises(KeyboardInterrupt), atomic_directory(dest) as tmp:
        raise KeyboardInterrupt
    (aborted,) = take_aborted()
    assert aborted.dest == dest and aborted.tmp == tmp and aborted.kept and not tmp.exists()
