"""What a stage receives from the outside to run its parallel work: an executor and a progress sink.

Stages never import ``pipeline``; the CLI hands them a ``concurrent.futures.Executor``-like object
(a process pool, or a dask.distributed client's executor) and an object that satisfies
:class:`Progress`. :func:`map_ordered` is the one way stages fan work out over it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Executor, Future, as_completed
from typing import Protocol, TypeVar

T = TypeVar("T")
R = TypeVar("R")


class ProgressTask(Protocol):
    def advance(self, amount: int = 1) -> None: ...

    def close(self) -> None: ...


class Progress(Protocol):
    """A progress display; the CLI passes a rich one, tests and libraries pass :class:`NullProgress`."""

    def task(self, description: str, total: int | None = None) -> ProgressTask: ...

    def log(self, message: str) -> None: ...


class _NullTask:
    def advance(self, amount: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


class NullProgress:
    """Progress that shows nothing (library use, tests)."""

    def task(self, description: str, total: int | None = None) -> ProgressTask:
        return _NullTask()

    def log(self, message: str) -> None:
        pass


class InlineExecutor(Executor):
    """Runs each task at submit time in this process: for one worker, debugging and profiling."""

    def submit(self, fn: Callable[..., R], /, *args: object, **kwargs: object) -> Future[R]:  # type: ignore[override]
        future: Future[R] = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # the future carries it to the caller, as a pool would
            future.set_exception(exc)
        return future


def map_ordered(
    executor: Executor,
    fn: Callable[[T], R],
    items: Iterable[T],
    *,
    progress: Progress,
    description: str,
) -> list[R]:
    """``[fn(item) for item in items]`` on the executor, results in input order, progress as they finish.

    The first failure cancels what has not started and is re-raised unchanged, so a stage's own error
    (with its clear message) reaches the CLI rather than a pool's wrapper.
    """
    work: Sequence[T] = list(items)
    task = progress.task(description, total=len(work))
    if isinstance(executor, InlineExecutor):
        # Submitting everything first would run every task before the first result is looked at: no
        # progress until the end, and a failure would not stop the tasks after it. Run them in turn.
        try:
            done: list[R] = []
            for item in work:
                done.append(fn(item))
                task.advance()
            return done
        finally:
            task.close()
    futures: dict[Future[R], int] = {executor.submit(fn, item): k for k, item in enumerate(work)}
    results: list[R | None] = [None] * len(work)
    try:
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            task.advance()
    except BaseException:
        for future in futures:
            future.cancel()
        raise
    finally:
        task.close()
    return results  # type: ignore[return-value]


def preset_store(preset: str, store: str) -> str:
    """Where the default pipeline (dvc.yaml) keeps a preset's store, e.g. ``data/field/raw.zarr``."""
    return f"data/{preset}/{store}.zarr"
