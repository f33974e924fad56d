"""What every command shares: the bare typer application, clean errors, and the common options.

Each command lives in its own module, ``pipeline/cli_<stage>.py`` (and ``pipeline/cli_info.py``), as a
plain function; ``pipeline/cli.py`` lists them and registers them on :func:`new_app`'s application.
Nothing registers itself at import.
"""

from __future__ import annotations

import functools
import os
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import click
import typer
from rich.markup import escape

from data_schema import CroptrailError
from data_schema.storage.atomic import committed_outputs, forget_committed
from data_schema.store import software_version
from pipeline.help import install_help_format
from pipeline.progress import stderr_console
from pipeline.signals import guarded

F = TypeVar("F", bound=Callable[..., Any])
EXIT_USER_ERROR = 2
EXIT_BUG = 1
#: Where a croptrail bug is reported (the project publishes no issue tracker address).
BUG_REPORTS = "the croptrail maintainers"


def what_was_written() -> str:
    """The last sentence of every error: every output is committed whole or not at all
    (``data_schema.storage.atomic.committed_outputs``), so what the failed command changed is exactly what it
    committed before the error."""
    # a committed temporary that was removed since (predict --bag's extracted stores) is no output of the command
    done = [p for p in dict.fromkeys(committed_outputs()) if "://" in p or os.path.lexists(p)]
    if not done:
        return "Nothing was written."
    return f"Written before the error (complete): {', '.join(done)}."


def friendly_errors(command: F) -> F:
    """Turn croptrail's own errors into a clean message and exit code 2; any other exception is a bug: its
    traceback, a request to report it, and exit code 1."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        forget_committed()
        try:
            with guarded():  # Ctrl-C / SIGTERM: temporaries removed, one line, exit 130 / 143 (pipeline/signals.py)
                return command(*args, **kwargs)
        except CroptrailError as exc:
            # escape(): paths and messages may hold '[...]', which rich would take as markup (or choke on)
            text = str(exc).rstrip()
            message = f"{text}{'' if text.endswith(('.', '!', '?')) else '.'} {what_was_written()}"
            stderr_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
            raise typer.Exit(EXIT_USER_ERROR) from None
        except (
            typer.Exit,
            typer.Abort,
            click.exceptions.Exit,
            click.exceptions.ClickException,
            click.exceptions.Abort,
        ):
            raise  # typer/click's own exits and usage errors (click's Exit is a RuntimeError)
        except Exception:  # anything else is a croptrail bug: the traceback, a request to report it, exit 1
            traceback.print_exc()
            stderr_console.print(
                f"[bold red]this is a bug in croptrail {escape(software_version())}[/]; please report it with the "
                f"command and the traceback above: {BUG_REPORTS}",
                highlight=False,
                soft_wrap=True,
            )
            raise typer.Exit(EXIT_BUG) from None

    return wrapper  # type: ignore[return-value]  # functools.wraps keeps the signature mypy cannot see through F


def _version(value: bool) -> None:
    if value:
        typer.echo(f"croptrail {software_version()}")
        raise typer.Exit()


def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    """croptrail: bags -> raw.zarr -> poses -> sequences -> registration -> models."""


def new_app() -> typer.Typer:
    """The ``croptrail`` application with its global options (``--version``) and no command yet."""
    install_help_format()
    app = typer.Typer(
        name="croptrail",
        help="Turn agricultural robot recordings into registered spatial-temporal training data.",
        no_args_is_help=True,
        pretty_exceptions_enable=False,
        add_completion=False,
    )
    app.callback()(main)
    return app


ParamsOption = Annotated[
    Path | None,
    typer.Option(
        "--params", metavar="FILE", help="Params file: one section per stage.", show_default="./params.yaml if present"
    ),
]
WorkersOption = Annotated[
    int | None,
    typer.Option(
        "--workers",
        metavar="N",
        help="Local worker processes of the process pool that runs the per-recording / per-pair work "
        "(not torch's DataLoader: that is train's --loader-workers).",
        show_default="all cores",
    ),
]
LayoutPresetOption = Annotated[
    str | None,
    typer.Option(
        "--preset",
        metavar="PRESET",
        help="Built-in data set (field or glasshouse) whose layout gives the default paths: data/<preset>/...",
        show_default="field",
    ),
]
SchedulerOption = Annotated[
    str | None,
    typer.Option(
        "--scheduler",
        metavar="ADDRESS",
        help="dask.distributed scheduler address (tcp://host:8786) to scale out instead of the local pool.",
        show_default="none: the local pool",
    ),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print the summary as one JSON object.")]
