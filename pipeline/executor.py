"""The executor stages run their per-recording and per-pair work on.

Local by default: a process pool over the machine's cores (forkserver, so Open3D/torch threads in the
parent are never forked). With ``scheduler`` naming a dask.distributed scheduler (``tcp://host:8786``)
the same work goes to that cluster through ``Client.get_executor()``, which is a
``concurrent.futures.Executor``, so stage code does not change.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import contextmanager
from typing import Protocol

from data_schema.errors import CroptrailError
from pipeline.signals import quiet_worker
from stages.runtime import InlineExecutor


class ExecutorError(CroptrailError):
    pass


class _DaskClient(Protocol):
    """What croptrail uses of ``distributed.Client`` (which has no type annotations)."""

    def get_executor(self) -> Executor: ...

    def close(self) -> None: ...


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def local_workers(scheduler: str | None = None, workers: int | None = None) -> int:
    """How many of :func:`make_executor`'s tasks run at once on this machine: 0 when a dask cluster runs them."""
    if scheduler:
        return 0
    if workers is not None and workers < 1:
        raise ExecutorError(
            f"--workers {workers}: give at least 1 worker process, or leave --workers out to use all "
            f"{default_workers()} cores of this machine. Nothing was run."
        )
    # More processes than cores only time-share them; the outputs do not depend on the count, so it is clamped.
    return min(workers, default_workers()) if workers is not None else default_workers()


@contextmanager
def make_executor(
    scheduler: str | None = None, workers: int | None = None, *, connect_timeout: float = 5.0
) -> Iterator[Executor]:
    """An executor for a stage: ``workers=1`` runs inline, ``scheduler`` connects to a dask cluster.

    ``connect_timeout`` (seconds) bounds the wait for an unreachable scheduler: dask retries refused
    connections until then, so a typo in ``--scheduler`` should not hang the command for long.
    """
    if scheduler:
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - dask[distributed] is a dependency
            raise ExecutorError(f"--scheduler needs dask.distributed, which does not import: {exc}") from None
        try:
            connect: Callable[..., _DaskClient] = Client
            client = connect(scheduler, timeout=f"{connect_timeout}s")
        except (OSError, TimeoutError, ValueError) as exc:  # ValueError: a malformed address
            raise ExecutorError(
                f"cannot reach the dask scheduler at {scheduler}: {exc}. Start one (`dask scheduler`) and "
                "workers that can import croptrail, or leave out --scheduler to run locally."
            ) from None
        try:
            yield client.get_executor()
        finally:
            client.close()
        return
    n = local_workers(None, workers)
    if n == 1:
        yield InlineExecutor()
        return
    context = multiprocessing.get_context("forkserver")
    _start_forkserver_deaf_to_ctrl_c()
    with ProcessPoolExecutor(
        max_workers=n, mp_context=context, initializer=quiet_worker, initargs=(os.getpid(),)
    ) as pool:
        try:
            yield pool
        except BaseException as exc:
            if not isinstance(exc, Exception):  # Ctrl-C / SIGTERM: stop the workers rather than wait for their tasks
                _stop_workers(pool)
            raise


def _start_forkserver_deaf_to_ctrl_c() -> None:
    """Start the forkserver with SIGINT blocked: the mask survives its exec and every fork, so a Ctrl-C sent to the
    whole process group while it (a fresh interpreter) or a worker or manager forked from it is still starting
    cannot print a KeyboardInterrupt traceback from there; the main process stops them (SIGTERM, not blocked)."""
    from multiprocessing import forkserver

    before = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        forkserver.ensure_running()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Terminate a pool's workers now (their tasks may be writing into a temporary output being removed)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # no public API before Python 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(timeout=10)
