"""Executors: inline, local process pool and dask.distributed, all driven through ``map_ordered``."""

from __future__ import annotations

import os
import socket
import time
from concurrent.futures import ProcessPoolExecutor

import pytest

from pipeline.context import stage_context
from pipeline.executor import ExecutorError, default_workers, local_workers, make_executor
from stages.runtime import InlineExecutor, NullProgress, map_ordered

ITEMS = list(range(6))


class StageFailure(Exception):
    """A stage's own error type: it must reach the caller as itself, not wrapped."""


def square_slowly(x: int) -> tuple[int, int]:
    """Later items finish first, so results in input order prove the reordering."""
    time.sleep(0.02 * (len(ITEMS) - x))
    return x * x, os.getpid()


def fail_on_three(x: int) -> int:
    if x == 3:
        raise StageFailure(f"frame {x} of rec0 has no depth; re-record it")
    return x


CALLS: list[int] = []


def record_and_fail_on_one(x: int) -> int:
    CALLS.append(x)
    if x == 1:
        raise ValueError("item 1 is bad")
    return x


class RecordingProgress:
    def __init__(self) -> None:
        self.tasks: list[dict] = []
        self.messages: list[str] = []

    def task(self, description: str, total: int | None = None):
        record = {"description": description, "total": total, "advanced": 0, "closed": False}
        self.tasks.append(record)

        class Task:
            def advance(self, amount: int = 1) -> None:
                record["advanced"] += amount

            def close(self) -> None:
                record["closed"] = True

        return Task()

    def log(self, message: str) -> None:
        self.messages.append(message)


def run_squares(executor) -> list[tuple[int, int]]:
    return map_ordered(executor, square_slowly, ITEMS, progress=NullProgress(), description="squares")


# -------------------------------------------------------------------------------------------- inline


def test_one_worker_runs_inline_in_order():
    with make_executor(workers=1) as executor:
        assert isinstance(executor, InlineExecutor)
        results = run_squares(executor)
    assert [r for r, _ in results] == [x * x for x in ITEMS]
    assert {pid for _, pid in results} == {os.getpid()}


def test_inline_error_reaches_the_caller_unchanged_and_stops_the_rest():
    CALLS.clear()
    progress = RecordingProgress()
    with make_executor(workers=1) as executor, pytest.raises(ValueError, match="^item 1 is bad$"):
        map_ordered(executor, record_and_fail_on_one, [0, 1, 2, 3], progress=progress, description="bad")
    assert CALLS == [0, 1]  # nothing after the failure ran
    assert progress.tasks == [{"description": "bad", "total": 4, "advanced": 1, "closed": True}]


def test_inline_error_type_and_message():
    with make_executor(workers=1) as executor, pytest.raises(StageFailure) as info:
        map_ordered(executor, fail_on_three, ITEMS, progress=NullProgress(), description="x")
    assert type(info.value) is StageFailure
    assert str(info.value) == "frame 3 of rec0 has no depth; re-record it"


def test_progress_counts_every_item():
    progress = RecordingProgress()
    with make_executor(workers=1) as executor:
        out = map_ordered(executor, fail_on_three, [0, 1, 2], progress=progress, description="count")
    assert out == [0, 1, 2]
    assert progress.tasks == [{"description": "count", "total": 3, "advanced": 3, "closed": True}]


def test_empty_work_list():
    with make_executor(workers=2) as executor:
        assert map_ordered(executor, fail_on_three, [], progress=NullProgress(), description="none") == []


# -------------------------------------------------------------------------------------- process pool


@pytest.mark.slow
def test_two_workers_use_a_process_pool_in_order():
    progress = RecordingProgress()
    with make_executor(workers=2) as executor:
        assert isinstance(executor, ProcessPoolExecutor)
        results = map_ordered(executor, square_slowly, ITEMS, progress=progress, description="squares")
    assert [r for r, _ in results] == [x * x for x in ITEMS]
    pids = {pid for _, pid in results}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2
    assert progress.tasks[0]["advanced"] == len(ITEMS) and progress.tasks[0]["closed"]


def test_process_pool_error_reaches_the_caller_unchanged():
    with make_executor(workers=2) as executor, pytest.raises(StageFailure) as info:
        map_ordered(executor, fail_on_three, ITEMS, progress=NullProgress(), description="x")
    assert type(info.value) is StageFailure
    assert str(info.value) == "frame 3 of rec0 has no depth; re-record it"


def test_invalid_worker_count():
    for bad in (-2, 0):
        with pytest.raises(ExecutorError, match=f"--workers {bad}: give at least 1"), make_executor(workers=bad):
            pass


def test_default_workers_is_positive():
    assert default_workers() >= 1


def test_local_workers_is_what_the_executor_runs_at_once_here():
    assert local_workers(None, 1) == 1 and local_workers(None, None) == default_workers()
    # more than the machine has: clamped (the outputs do not depend on the count); stage_context says so
    assert local_workers(None, default_workers() + 5) == default_workers()
    assert local_workers("tcp://elsewhere:8786", 3) == 0  # a cluster's cores are not this machine's
    with pytest.raises(ExecutorError, match="--workers -2: give at least 1"):
        local_workers(None, -2)


def test_a_worker_count_above_the_cores_is_clamped_with_a_notice(capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.context import stage_context

    many = default_workers() + 3
    with stage_context(workers=many) as ctx:
        assert ctx.workers == default_workers()
    assert f"--workers {many}: this machine has {default_workers()} cores" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- dask


@pytest.fixture(scope="module")
def cluster():
    import distributed  # a dependency (dask[distributed]): no skip if it is missing

    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as local:
        yield local


def test_dask_cluster_gives_the_same_results(cluster):
    with make_executor(scheduler=cluster.scheduler_address) as executor:
        results = run_squares(executor)
    assert [r for r, _ in results] == [x * x for x in ITEMS]


def test_stage_context_on_a_dask_cluster(cluster):
    with stage_context(cluster.scheduler_address, progress=NullProgress()) as ctx:
        assert ctx.workers == 0 and not isinstance(ctx.executor, (InlineExecutor, ProcessPoolExecutor))
        assert [r for r, _ in run_squares(ctx.executor)] == [x * x for x in ITEMS]


def test_dask_error_reaches_the_caller_unchanged(cluster):
    with make_executor(scheduler=cluster.scheduler_address) as executor, pytest.raises(StageFailure) as info:
        map_ordered(executor, fail_on_three, ITEMS, progress=NullProgress(), description="x")
    assert type(info.value) is StageFailure
    assert str(info.value) == "frame 3 of rec0 has no depth; re-record it"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_is_a_clear_error_quickly():
    address = f"tcp://127.0.0.1:{_free_port()}"
    start = time.monotonic()
    with pytest.raises(ExecutorError) as info, make_executor(scheduler=address, connect_timeout=1.0):
        pytest.fail("must not get an executor")
    assert time.monotonic() - start < 5
    message = str(info.value)
    assert f"cannot reach the dask scheduler at {address}" in message
    assert "leave out --scheduler" in message


def test_malformed_scheduler_address_is_a_clear_error():
    with (
        pytest.raises(ExecutorError, match="cannot reach the dask scheduler at not-an-address"),
        make_executor(scheduler="not-an-address", connect_timeout=1.0),
    ):
        pass


@pytest.mark.slow
def test_pool_workers_end_soon_after_a_kill_9_of_the_main_process(tmp_path) -> None:
    """A forkserver worker's parent is the forkserver, not the command: without ``exit_with`` the workers (and the
    forkserver) of a ``kill -9``-ed command idled forever."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "main.py"
    script.write_text(
        "import os, time\n"
        "from pipeline.executor import make_executor\n"
        "if __name__ == '__main__':\n"
        "    with make_executor(None, 2) as pool:\n"
        "        futures = [pool.submit(os.getpid) for _ in range(8)]\n"
        "        print(' '.join(str(p) for p in sorted({f.result() for f in futures})), flush=True)\n"
        "        time.sleep(60)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    main = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert main.stdout is not None
        workers = [int(p) for p in main.stdout.readline().split()]
        assert workers and main.pid not in workers
        main.send_signal(signal.SIGKILL)
        main.wait(timeout=10)
        deadline = time.monotonic() + 10
        alive = workers
        while alive and time.monotonic() < deadline:
            time.sleep(0.2)
            alive = [p for p in workers if os.path.exists(f"/proc/{p}") and "Z" not in _state(p)]
        assert not alive, f"workers {alive} outlived their killed command"
    finally:
        main.kill()


def _state(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"
