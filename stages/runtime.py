"""What a stage receives from the outside: one :class:`StageContext`, the second argument of every ``run``.

Every stage has the same entry point, ``run(config, ctx)``. Stages never import ``pipeline``; the CLI
builds the context (a ``concurrent.futures.Executor``-like object -- a process pool, or a
dask.distributed client's executor --, a rich :class:`Progress`, the worker count and the device) and
library users or tests take :meth:`StageContext.inline`. :func:`map_ordered` is the one way stages
fan work out over the executor.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Executor, Future, as_completed
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, TypeVar

from data_schema.errors import CroptrailError
from data_schema.raw import RawStore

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

    def submit(self, fn: Callable[..., R], /, *args: object, **kwargs: object) -> Future[R]:
        future: Future[R] = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # the future carries it to the caller, as a pool would
            future.set_exception(exc)
        return future


@dataclass(frozen=True)
class StageContext:
    """How a stage runs, as opposed to what it computes (its config): the same for every stage.

    ``workers`` is how many of the executor's tasks run at once on this machine (1 inline; 0 when they
    run on a remote cluster, whose cores are not this machine's to divide). ``device`` is the torch
    device a stage uses where its config leaves the choice open (``auto``: cuda when available).
    ``progress_bar`` asks a stage with its own bar (train: Lightning's) to show it.
    """

    executor: Executor
    progress: Progress
    workers: int = 1
    device: str = "auto"
    progress_bar: bool = False

    @classmethod
    def inline(cls, progress: Progress | None = None, *, device: str = "auto") -> StageContext:
        """Everything in this process, in turn, silently: library use, tests, debugging and profiling."""
        return cls(InlineExecutor(), progress or NullProgress(), workers=1, device=device)


def exit_with(main_pid: int, poll_s: float = 1.0) -> None:
    """In a helper process (a pool worker, a multiprocessing manager): end this process soon after ``main_pid``
    is gone. A ``kill -9`` of a command reaches only its main process; forkserver children are not its children
    (``PR_SET_PDEATHSIG`` watches the forkserver, which lives on), so without this they would idle, or write
    into a temporary the next run's recovery has removed, forever. A daemon thread polls the pid (a reused pid
    within one poll is not a practical risk)."""

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            try:
                os.kill(main_pid, 0)
            except ProcessLookupError:
                os._exit(70)  # EX_SOFTWARE; no clean-up to run: the command that owned the work is gone
            except PermissionError:  # the pid now belongs to another user's process: ours is gone
                os._exit(70)

    threading.Thread(target=watch, name=f"exit-with-{main_pid}", daemon=True).start()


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
    return results  # type: ignore[return-value]  # every slot was filled: each future set its own index


#: The one default layout of the built-in data (dvc.yaml passes the same paths explicitly): the simulator's bags
#: of a preset under ``data/bags/<preset>``, every store of it under ``data/<preset>/``.
DATA_ROOT = "data"


def preset_bags(preset: str) -> str:
    """Where the default pipeline keeps a preset's simulated bags, e.g. ``data/bags/field``."""
    return f"{DATA_ROOT}/bags/{preset}"


def preset_store(preset: str, store: str) -> str:
    """Where the default pipeline (dvc.yaml) keeps a preset's store, e.g. ``data/field/raw.zarr``."""
    return f"{DATA_ROOT}/{preset}/{store}.zarr"


def layout_path(rule: str, preset: str) -> str:
    """Where the default layout puts a field declared with ``layout=rule`` (``stages.options.facts``) for ``preset``:
    ``bags`` -> :func:`preset_bags`, a report folder (``reports/refine``) -> one per preset, a store name -> :func:`
    preset_store`. The one home of the default paths: configs, ``--help`` and docs/options.md all read it here."""
    if rule == "bags":
        return preset_bags(preset)
    if "/" in rule:
        return f"{rule}/{preset}"
    return preset_store(preset, rule)


@dataclass(frozen=True)
class InputStores:
    """The stores a model reads: raw frames, sample sequences and (for ST models) their registration."""

    raw: str
    sequences: str
    registration: str | None


class ReadsModelStores:
    """What the configs of the stages that read a model's stores (train, evaluate) share: the stores by the one rule
    of :func:`input_stores`. A mixin of their pydantic configs, which declare the fields themselves."""

    if TYPE_CHECKING:  # the fields of the config it is mixed into (no annotations at run time: pydantic's own)
        preset: str
        raw: str | None
        sequences: str | None
        registration: str | None

    @property
    def stores(self) -> InputStores:
        """raw, sequences and registration paths, defaulted by :func:`input_stores`."""
        return input_stores(self.preset, raw=self.raw, sequences=self.sequences, registration=self.registration)

    @property
    def raw_path(self) -> str:
        return self.stores.raw

    @property
    def sequences_path(self) -> str:
        return self.stores.sequences

    @property
    def registration_path(self) -> str | None:
        return self.stores.registration


def input_stores(
    preset: str, *, raw: str | None = None, sequences: str | None = None, registration: str | None = None
) -> InputStores:
    """The stores train and evaluate read, by one rule (the same for both stages).

    A store given is used as given. ``raw`` and ``sequences`` left out are the preset's
    (:func:`preset_store`, ``data/<preset>/...``). ``registration`` left out is the preset's only when
    neither ``raw`` nor ``sequences`` was given: stores named explicitly are a layout of their own, and
    the preset's registration would have been computed from other stores; it is then None, and a
    spatial-temporal model asks for ``--registration``.
    """
    preset_registration = None if raw or sequences else preset_store(preset, "registration")
    return InputStores(
        raw=raw or preset_store(preset, "raw"),
        sequences=sequences or preset_store(preset, "sequences"),
        registration=registration or preset_registration,
    )


class PresetMismatchError(CroptrailError):
    """A stage was asked for one preset's setup on a store of the other's data."""


def check_store_preset(preset: str, raw: RawStore, what: str) -> None:
    """Refuse to run ``what`` with the setup of ``preset`` on a raw store that records another data set kind (the
    fusion levels and the metric of one preset are wrong for the other's data). A store that records none is taken
    as given."""
    setup = raw.setup
    if setup.preset is not None and setup.preset != preset:
        raise PresetMismatchError(
            f"{what} was asked for the {preset!r} setup, but {raw.path} holds {setup.preset!r} data (extract recorded "
            f"it from the {setup.source}). Run it with --preset {setup.preset} (the CLI takes the store's preset when "
            f"--preset is left out), or give it a {preset} store."
        )
