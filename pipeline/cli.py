"""The ``croptrail`` command: one sub-command per stage plus ``info``.

Every command turns a :class:`CroptrailError` into a one-paragraph message on stderr and a non-zero
exit code; tracebacks are for bugs only.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.table import Table

from data_schema import CroptrailError, describe, open_store
from data_schema.store import software_version
from pipeline.progress import stderr_console

app = typer.Typer(
    name="croptrail",
    help="Turn agricultural robot recordings into registered spatial-temporal training data.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

F = TypeVar("F", bound=Callable[..., Any])
EXIT_USER_ERROR = 2


def friendly_errors(command: F) -> F:
    """Turn croptrail's own errors into a clean message and exit code 2."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except CroptrailError as exc:
            stderr_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(EXIT_USER_ERROR) from None

    return wrapper  # type: ignore[return-value]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"croptrail {software_version()}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")] = False,
) -> None:
    """croptrail: bags -> raw.zarr -> poses -> sequences -> registration -> models."""


@app.command()
@friendly_errors
def info(
    store: Annotated[str, typer.Argument(help="Path of a croptrail zarr store.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of tables.")] = False,
) -> None:
    """Validate a croptrail store and summarise it (kind, version, groups, arrays, size)."""
    summary = describe(open_store(store))
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    _print_summary(summary, Console())


def _print_summary(summary: dict[str, Any], console: Console) -> None:
    size = summary["size_bytes"]
    console.print(
        f"[bold]{summary['path']}[/]: croptrail [cyan]{summary['kind']}[/] store, schema version {summary['version']}, "
        f"written by croptrail {summary['software']} on {summary['created']}"
        + (f", {size / 1e6:.1f} MB on disk" if size is not None else ""),
        highlight=False,
    )
    for name, group in summary["groups"].items():
        counts = ", ".join(f"{v} {k}" for k, v in group.items() if k not in ("arrays", "attrs"))
        table = Table(title=f"{'/'.join(summary['levels'])} {name} ({counts})", title_justify="left")
        for column in ("array", "dims", "shape", "dtype", "chunks", "shards", "units"):
            table.add_column(column)
        for path, a in group["arrays"].items():
            table.add_row(
                path, ", ".join(a["dims"]), "x".join(map(str, a["shape"])), a["dtype"],
                "x".join(map(str, a["chunks"])), "x".join(map(str, a["shards"])) if a["shards"] else "-", a["units"] or "-",
            )
        console.print(table)
        if group["attrs"]:
            console.print("  " + "; ".join(f"{k}: {v}" for k, v in group["attrs"].items()), highlight=False)
