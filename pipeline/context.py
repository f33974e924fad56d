"""The :class:`~stages.runtime.StageContext` every command runs its stage with.

One place decides how a stage runs from the command line: the executor of ``--scheduler``/``--workers``
(:func:`~pipeline.executor.make_executor`), the worker count it runs at once here, and the rich progress
display on stderr. Each ``pipeline/cli_<stage>.py`` then only turns options into a config and calls
``stage.run(config, ctx)``.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext

from pipeline.executor import local_workers, make_executor
from pipeline.progress import RichProgress
from stages.runtime import Progress, StageContext


@contextmanager
def stage_context(
    scheduler: str | None = None,
    workers: int | None = None,
    *,
    progress: Progress | None = None,
    progress_bar: bool = False,
    device: str = "auto",
) -> Iterator[StageContext]:
    """A context for one stage run; the executor (and a pool's processes) and the display end with the block.

    ``progress`` replaces the rich display (train logs lines, Lightning draws its own bar);
    ``workers=1`` runs inline in this process, which stages without parallel work use.
    """
    count = local_workers(scheduler, workers)
    if workers is not None and not scheduler and count < workers:
        print(f"--workers {workers}: this machine has {count} cores; using {count} worker processes.", file=sys.stderr)
    display: AbstractContextManager[Progress] = RichProgress() if progress is None else nullcontext(progress)
    with make_executor(scheduler, count or workers) as executor, display as shown:
        yield StageContext(executor, shown, workers=count, device=device, progress_bar=progress_bar)
