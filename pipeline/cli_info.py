"""``croptrail info``: validate a store and summarise it, as tables for people or one JSON object for scripts."""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from data_schema import describe, open_store
from pipeline.app import friendly_errors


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
        f"[bold]{escape(summary['path'])}[/]: croptrail [cyan]{summary['kind']}[/] store, "
        f"schema version {summary['version']}, "
        f"written by croptrail {summary['software']} on {summary['created']}"
        + (f", {size / 1e6:.1f} MB on disk" if size is not None else ""),
        highlight=False,
    )
    for name, group in summary["groups"].items():
        counts = ", ".join(f"{v} {k}" for k, v in group.items() if k not in ("arrays", "attrs"))
        table = Table(title=escape(f"{'/'.join(summary['levels'])} {name} ({counts})"), title_justify="left")
        # Never hide text behind an ellipsis (output is often piped, i.e. 80 columns): array names keep
        # their full width, the other cells fold onto more lines.
        table.add_column("array", no_wrap=True, min_width=max((len(p) for p in group["arrays"]), default=5))
        for column in ("dims", "shape", "dtype", "chunks", "shards", "units"):
            table.add_column(column, overflow="fold")
        for path, a in group["arrays"].items():
            table.add_row(
                path,
                ", ".join(a["dims"]),
                "x".join(map(str, a["shape"])),
                a["dtype"],
                "x".join(map(str, a["chunks"])),
                "x".join(map(str, a["shards"])) if a["shards"] else "-",
                a["units"] or "-",
            )
        console.print(table)
        if group["attrs"]:
            console.print("  " + escape("; ".join(f"{k}: {v}" for k, v in group["attrs"].items())), highlight=False)
