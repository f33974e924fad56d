"""``croptrail info``: validate a store and summarise it, as tables for people or one JSON object for scripts."""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from data_schema import describe, open_store
from data_schema.errors import CorruptedChunkError, StoreError
from data_schema.spec import WRITER_STAGE
from data_schema.storage.location import is_remote
from data_schema.storage.remote import verify_commit
from data_schema.storage.verify import VerifyReport, count_files, verify_store
from data_schema.store import Store
from pipeline.app import friendly_errors
from pipeline.progress import RichProgress
from pipeline.summary import SummaryTable, fit_table


@friendly_errors
def info(
    store: Annotated[str, typer.Argument(metavar="STORE", help="Path of a croptrail zarr store.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of tables.")] = False,
    verify: Annotated[
        bool,
        typer.Option(
            "--verify",
            help="Also read and decode every chunk of every array (checksums), list the corrupted ones by array, "
            "chunk index and file, and exit 2 when there is any.",
        ),
    ] = False,
    recordings: Annotated[
        bool,
        typer.Option(
            "--recordings", help="One table per group (recording) instead of one block per array across groups."
        ),
    ] = False,
) -> None:
    """Validate a croptrail store and summarise it (kind, version, groups, arrays, size)."""
    opened = open_store(store)
    summary = describe(opened)
    report = _verify(opened) if verify else None
    remote_problems = verify_commit(opened.path) if verify and is_remote(opened.path) else []
    if as_json:
        if report is not None:
            summary["verify"] = {**report.to_json(), "commit_problems": remote_problems}
        typer.echo(json.dumps(summary, indent=2))
    else:
        console = Console()
        _print_summary(summary, console, per_group=recordings)
        if report is not None:
            _print_report(report, console, remote=is_remote(opened.path))
            for problem in remote_problems:
                console.print(f"[bold red]commit record:[/] {escape(problem)}", highlight=False)
    if remote_problems:
        raise StoreError(
            f"{store}: its objects differ from its commit record ({'; '.join(remote_problems)}): objects were "
            f"removed or replaced after the commit. Re-run `{WRITER_STAGE.get(opened.kind, opened.kind)}`."
        )
    if report is not None and not report.ok:
        files = len({c.file for c in report.corrupt})
        raise CorruptedChunkError(
            f"{store}: {len(report.corrupt)} corrupted chunk(s) or shard index(es) in {files} file(s), listed "
            f"{'in the JSON' if as_json else 'above'}. Re-run `{WRITER_STAGE.get(opened.kind, opened.kind)}` to "
            "rewrite the store (or restore it from a copy)."
        )


def _verify(store: Store) -> VerifyReport:
    with RichProgress() as progress:
        task = progress.task(f"verify {store.path}", total=count_files(store))
        report = verify_store(store, task.advance)
        task.close()
    return report


def _print_report(report: VerifyReport, console: Console, *, remote: bool = False) -> None:
    files = (
        f"{report.files_expected} files (object count and bytes checked against the commit record)"
        if remote
        else f"{report.files_present} of {report.files_expected} files present (absent ones hold only fill values), "
        f"{report.bytes_read / 1e6:.1f} MB read"
    )
    console.print(
        f"verified {report.arrays} arrays: {files}, {report.chunks_decoded} chunks decoded: "
        + ("[green]no corrupted chunk[/]" if report.ok else f"[bold red]{len(report.corrupt)} corrupted[/]"),
        highlight=False,
    )
    if report.unchecksummed:
        console.print(
            f"[yellow]warning:[/] {len(report.unchecksummed)} array(s) were written without chunk checksums (an older "
            "croptrail), so a damaged chunk there can decode to wrong values unnoticed: "
            + escape(", ".join(report.unchecksummed)),
            highlight=False,
        )
    if report.corrupt:
        rows = [
            [c.array, "all" if c.chunk is None else ",".join(map(str, c.chunk)), c.file, c.reason]
            for c in report.corrupt
        ]
        table = SummaryTable("corrupted chunks", ("array", "chunk", "file", "reason"), rows)
        for part in fit_table(table, console.width):
            console.print(part)


ARRAY_COLUMNS = ("array", "dims", "shape", "dtype", "chunks", "shards", "units")


def _array_row(name: str, a: dict[str, Any], shape: str) -> list[str]:
    """One array's row of the info tables (``shape`` as shown: one group's, or ranges across groups)."""
    return [
        name,
        ", ".join(a["dims"]),
        shape,
        a["dtype"],
        "x".join(map(str, a["chunks"])),
        "x".join(map(str, a["shards"])) if a["shards"] else "-",
        a["units"] or "-",
    ]


def _span(values: list[int]) -> str:
    low, high = min(values), max(values)
    return str(low) if low == high else f"{low}-{high}"


def _print_across(summary: dict[str, Any], console: Console) -> None:
    """One block per array kind across every group (recording): the shape's varying sizes as ranges."""
    groups = summary["groups"]
    level = "/".join(summary["levels"]) or "group"
    count_rows = [
        [name, ", ".join(f"{v} {k}" for k, v in group.items() if k not in ("arrays", "attrs")) or "-"]
        for name, group in groups.items()
    ]
    for part in fit_table(SummaryTable(f"{len(groups)} {level}(s)", (level, "holds"), count_rows), console.width):
        console.print(part)
    arrays: dict[str, list[dict[str, Any]]] = {}
    for group in groups.values():
        for path, a in group["arrays"].items():
            arrays.setdefault(path, []).append(a)
    rows = []
    for path, found in arrays.items():
        first = found[0]
        shape = "x".join(_span([a["shape"][k] for a in found]) for k in range(len(first["shape"])))
        partial = f" ({len(found)} of {len(groups)})" if len(found) < len(groups) else ""
        rows.append(_array_row(path + partial, first, shape))
    table = SummaryTable(
        f"arrays across the {level}s (ranges over them; --recordings: one table each)",
        ARRAY_COLUMNS,
        rows,
    )
    for part in fit_table(table, console.width):
        console.print(part)
    attrs = [g["attrs"] for g in groups.values() if g["attrs"]]
    if attrs:
        same = {k: v for k, v in attrs[0].items() if all(a.get(k) == v for a in attrs)}
        differ = sorted({k for a in attrs for k in a} - set(same))
        if same:
            console.print("  " + escape("; ".join(f"{k}: {v}" for k, v in same.items())), highlight=False)
        if differ:
            console.print(f"  differ between {level}s: {escape(', '.join(differ))} (--recordings)", highlight=False)


def _print_summary(summary: dict[str, Any], console: Console, *, per_group: bool = False) -> None:
    size = summary["size_bytes"]
    console.print(
        f"[bold]{escape(summary['path'])}[/]: croptrail [cyan]{summary['kind']}[/] store, "
        f"schema version {summary['version']}, "
        f"written by croptrail {summary['software']} on {summary['created']}"
        + (f", {size / 1e6:.1f} MB on disk" if size is not None else ""),
        highlight=False,
    )
    if not per_group and len(summary["groups"]) > 1:
        _print_across(summary, console)
        return
    for name, group in summary["groups"].items():
        counts = ", ".join(f"{v} {k}" for k, v in group.items() if k not in ("arrays", "attrs"))
        rows = [_array_row(path, a, "x".join(map(str, a["shape"]))) for path, a in group["arrays"].items()]
        # fits the width (80 when piped) without cutting an array name or breaking a value mid-word
        table = SummaryTable(
            f"{'/'.join(summary['levels'])} {name} ({counts})",
            ARRAY_COLUMNS,
            rows,
        )
        for part in fit_table(table, console.width):
            console.print(part)
        if group["attrs"]:
            console.print("  " + escape("; ".join(f"{k}: {v}" for k, v in group["attrs"].items())), highlight=False)
