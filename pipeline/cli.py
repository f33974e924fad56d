"""The ``croptrail`` command: one sub-command per stage plus ``info``, registered here in this order.

Each command is a plain function in its own ``pipeline/cli_<name>.py``; :data:`COMMANDS` lists them in
the order ``croptrail --help`` shows them, and :func:`build_app` registers them on a fresh application,
so importing a command module has no effect on the CLI. Every command turns a :class:`CroptrailError`
into a one-paragraph message on stderr and a non-zero exit code; tracebacks are for bugs only.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Sequence
from typing import Any

import typer

from pipeline.app import new_app
from pipeline.cli_copy import copy
from pipeline.cli_evaluate import evaluate
from pipeline.cli_extract import extract
from pipeline.cli_info import info
from pipeline.cli_nuisances import nuisances
from pipeline.cli_predict import predict
from pipeline.cli_refine import refine
from pipeline.cli_register import register
from pipeline.cli_robustness import robustness
from pipeline.cli_sequences import sequences
from pipeline.cli_simulate import simulate
from pipeline.cli_train import train

#: The commands, in the order of ``croptrail --help``: the store summary, then the stages.
COMMANDS: tuple[Callable[..., Any], ...] = (
    info,
    simulate,
    extract,
    sequences,
    register,
    refine,
    train,
    evaluate,
    robustness,
    nuisances,
    predict,
    copy,
)


def build_app(commands: Sequence[Callable[..., Any]] = COMMANDS) -> typer.Typer:
    """A ``croptrail`` application with ``commands`` registered (each named after its function)."""
    app = new_app()
    for command in commands:
        app.command()(command)
    return app


def main(argv: Sequence[str] | None = None) -> None:
    """The entry point of pyproject's ``croptrail`` script: an application with only the command that runs, so that
    only its stage config is imported (a command's options come from its config: ``pipeline/options.py``); the whole
    application for ``croptrail --help``, ``--version`` and a name that is no command (typer's own messages)."""
    args = list(sys.argv[1:] if argv is None else argv)
    chosen = [c for c in COMMANDS if args and c.__name__ == args[0]]
    build_app(chosen or COMMANDS)(args=args, prog_name="croptrail")


@functools.cache
def _whole_app() -> typer.Typer:
    return build_app()


def __getattr__(name: str) -> Any:
    """``pipeline.cli.app``: the whole application (tests invoke it), built on first use."""
    if name == "app":
        return _whole_app()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if __name__ == "__main__":  # python -m pipeline.cli, as the croptrail script
    main()
