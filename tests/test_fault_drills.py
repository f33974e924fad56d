"""Fault drills, tiny: kill -9 during extract, Ctrl-C during extract, a full disk,
train's output lock (a second run refused, a killed run's lock taken over) and kill -9 during train, then --resume.

The full drills (20 kill points per stage, 20 SIGINTs) are ``benchmarks/drill_kill.py`` and
``benchmarks/drill_sigint.py``; these are their smallest versions, in the suite.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch
from conftest import snapshot, write_raw
from train_helpers import build_stores, tiny_config

from data_schema import open_store
from data_schema.errors import DiskFullError, OutputLockedError
from data_schema.storage.atomic import lock_path
from models.trained import LAST
from stages.train import run as train

pytestmark = pytest.mark.drill

#: the installed entry point, as a user runs it (under `python -m pipeline.cli` the exit status after Ctrl-C is
#: sometimes -2 instead of 130, not understood yet)
CROPTRAIL = [str(Path(sys.executable).with_name("croptrail"))]


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def _start_and_wait_for_lock(args: list[str], out: Path, cwd: Path) -> subprocess.Popen[str] | None:
    """Start ``croptrail args``; return it once it holds ``out``'s lock (None when it finished first)."""
    proc = subprocess.Popen(
        [*CROPTRAIL, *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    while proc.poll() is None:
        if lock_path(out).exists():
            return proc
        time.sleep(0.005)
    return None


@pytest.fixture
def extracted(simulated_bag: Callable[..., Path], tmp_path: Path) -> tuple[Path, Path, dict[str, bytes]]:
    """(bag, raw.zarr of a first extract, its files' bytes)."""
    bag = simulated_bag()
    out = tmp_path / "raw.zarr"
    subprocess.run([*CROPTRAIL, "extract", str(bag), "--out", str(out), "--workers", "1"], check=True, cwd=tmp_path)
    return bag, out, snapshot(out)


def test_kill_9_during_extract_keeps_the_old_store_and_the_next_run_cleans_up(
    extracted: tuple[Path, Path, dict[str, bytes]], tmp_path: Path
) -> None:
    bag, out, before = extracted
    args = ["extract", str(bag), "--out", str(out), "--workers", "1"]
    killed = 0
    for delay in (0.0, 0.15, 0.4):
        proc = _start_and_wait_for_lock(args, out, tmp_path)
        if proc is None:
            continue  # it finished before the lock was seen: no kill point
        time.sleep(delay)
        proc.kill()
        proc.communicate()
        killed += proc.returncode == -signal.SIGKILL
        after = snapshot(out)
        # the old store byte for byte, or (killed after the rename) the complete new one
        assert after == before or (set(after) == set(before) and open_store(out, "raw")), f"kill at +{delay} s"
    assert killed >= 1, "no run was killed while writing"
    done = subprocess.run([*CROPTRAIL, *args], cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert _leftovers(tmp_path) == []  # no temporary, marker, lock or old copy is left
    assert set(snapshot(out)) == set(before)


def test_ctrl_c_during_extract_removes_the_temporary_and_says_so(
    extracted: tuple[Path, Path, dict[str, bytes]], tmp_path: Path
) -> None:
    bag, out, before = extracted
    proc = _start_and_wait_for_lock(["extract", str(bag), "--out", str(out), "--workers", "2"], out, tmp_path)
    if proc is None:
        pytest.skip("extract finished before its lock was seen")
    time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    _, stderr = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip("extract finished before the signal arrived")
    assert proc.returncode == 130, stderr
    lines = [line for line in stderr.splitlines() if line.startswith("interrupted")]
    assert len(lines) == 1 and "SIGINT" in lines[0], stderr
    assert "Traceback" not in stderr
    assert _leftovers(tmp_path) == []
    assert snapshot(out) == before


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 1 MB tmpfs, or a skip where this machine does not allow mounting one (not root, no tmpfs)."""
    mount = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    mount.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root and mount(8)")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1M", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], check=False)


def test_a_full_disk_is_a_clear_error_and_leaves_the_old_store(small_disk: Path) -> None:
    out = write_raw(small_disk / "raw.zarr")  # 5 frames: fits
    before = snapshot(out)
    with pytest.raises(DiskFullError) as caught:
        write_raw(out, frames=400)  # ~1.5 MB of incompressible frames: does not
    message = str(caught.value)
    assert "no space left on device" in message.lower() and str(out) in message and "as it was" in message
    assert snapshot(out) == before
    assert _leftovers(small_disk) == []


# --------------------------------------------------------------------------------------------- train's lock


@pytest.fixture(scope="module")
def train_stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return build_stores(tmp_path_factory.mktemp("drill-train-stores"))


def _hold_lock(out: Path) -> subprocess.Popen[str]:
    """Another process that holds ``out``'s output lock until it is killed."""
    hold = (
        "import sys, time; from data_schema.storage.atomic import output_lock; "
        "lock = output_lock(sys.argv[1]); lock.__enter__(); print('held', flush=True); time.sleep(300)"
    )
    proc = subprocess.Popen([sys.executable, "-c", hold, str(out)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


def test_train_refuses_an_out_that_another_run_holds_and_takes_over_a_killed_runs_lock(
    train_stores: dict[str, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    out = tmp_path / "unet"
    holder = _hold_lock(out)
    try:
        with pytest.raises(OutputLockedError, match=rf"{out}.*pid {holder.pid} on .*holds the lock"):
            train(tiny_config(train_stores, out, "unet-random"))
        assert not out.exists()  # refused before anything was written
    finally:
        holder.kill()  # kill -9: its lock file stays, naming a dead process
        holder.wait()
    assert lock_path(out).exists()
    with caplog.at_level(logging.WARNING, logger="croptrail.outputs"):
        summary = train(tiny_config(train_stores, out, "unet-random"))
    assert summary.steps > 0 and (out / "model.json").exists()
    assert f"took over the stale lock {lock_path(out)} of pid {holder.pid}" in caplog.text
    assert _leftovers(tmp_path) == []  # the lock is gone after the run


def test_kill_9_during_train_then_resume(train_stores: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "unet"
    args = ["train", "--model", "unet", "--spacing", "random", "--raw", str(train_stores["raw"])]
    args += ["--sequences", str(train_stores["sequences"]), "--out", str(out), "--size", "64x48", "--width", "0.0625"]
    args += ["--steps", "1000", "--val-every-steps", "2", "--batch-size", "2", "--threads", "1", "--no-progress"]
    proc = subprocess.Popen(
        [*CROPTRAIL, *args], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while proc.poll() is None and not (out / LAST).exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    os.killpg(proc.pid, signal.SIGKILL)  # the run and its workers, mid-training
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL and lock_path(out).exists() and not (out / "model.json").exists()
    step = int(torch.load(out / LAST, map_location="cpu", weights_only=True)["global_step"])  # saved atomically
    summary = train(tiny_config(train_stores, out, "unet-random", epochs=None, steps=step + 2, resume=True))
    assert summary.resumed and summary.steps == step + 2
    assert (out / "model.json").exists() and _leftovers(tmp_path) == []
