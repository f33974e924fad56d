"""Every command's closing summary: tables that fit the terminal, on stdout; or the same summary as one JSON object.

A summary is data (:class:`Summary`: JSON-able values) plus what people read (tables, lines, warnings). It goes to
stdout, so ``croptrail extract ... > log`` keeps it; progress bars and passing notices stay on stderr.

Tables fit the console's width (80 columns when piped, ``COLUMNS`` if set) and never cut a name or break a value
mid-word, in this order of preference:

1. a boxed table, every cell on one line at its natural width, or else with the headers wrapped at their spaces
   (``odom coverage`` over two lines), cells still whole;
2. the same without the box (two spaces between columns, a rule under the headers), then with cells also wrapped
   at their spaces (``frame, y, x,`` / ``channel``), never inside a word;
3. cells of columns marked ``abbreviate`` shortened in the middle, keeping the distinguishing tail
   (:func:`abbreviate_middle`: ``/husky_…/odom``);
4. one block per row, ``header: value`` lines under the row's first cell, which always fits.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich import box
from rich.console import Console
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from pipeline.progress import stderr_console

#: The shortest a middle-abbreviated cell gets (below it, the row-block layout reads better).
MIN_ABBREVIATED = 12
ELLIPSIS = "…"


def points(estimate: Any) -> str:
    """A difference in points: +4.0 [-1.5, +9.4]; the mean alone where one seed gives no interval; n/a where it is
    undefined (no pixel to score)."""
    if estimate is None or math.isnan(estimate.mean):
        return "n/a"
    if math.isnan(estimate.lo) or math.isnan(estimate.hi):
        return f"{100 * estimate.mean:+.1f}"
    return f"{100 * estimate.mean:+.1f} [{100 * estimate.lo:+.1f}, {100 * estimate.hi:+.1f}]"


def stdout_console() -> Console:
    """The console summaries print on: stdout, as wide as the terminal (80 when piped, unless ``COLUMNS`` says)."""
    return Console(file=sys.stdout, highlight=False)


def abbreviate_middle(text: str, width: int) -> str:
    """``text`` in at most ``width`` characters, the middle replaced by ``…``: its head and, longer, its tail.

    The tail is what tells similar names apart (``field_0000_003``, ``…/odom``); a ``/`` near the cut is
    kept so the tail starts at a path component.
    """
    if len(text) <= width:
        return text
    if width <= 1:
        return ELLIPSIS[:width]
    keep = width - 1
    tail = keep - keep // 3
    head = keep - tail
    end = text[len(text) - tail :]
    slash = end.find("/")
    if 0 < slash <= tail // 3:  # start the tail at a path component; give the saved characters to the head
        end = end[slash:]
        head = keep - len(end)
    return text[:head] + ELLIPSIS + end


@dataclass(frozen=True)
class SummaryTable:
    """A table of plain strings; ``abbreviate`` names the columns whose cells may be shortened in the middle."""

    title: str
    columns: Sequence[str]
    rows: Sequence[Sequence[str]]
    abbreviate: frozenset[str] = frozenset()

    def __post_init__(self) -> None:
        for row in self.rows:
            if len(row) != len(self.columns):
                raise ValueError(f"row {list(row)} has {len(row)} cells for {len(self.columns)} columns")


def _rendered_width(renderable: Any) -> int:
    """The widest line ``renderable`` prints as, on an unbounded console."""
    console = Console(file=io.StringIO(), width=100_000, color_system=None, highlight=False)
    with console.capture() as captured:
        console.print(renderable)
    return max((len(line.rstrip()) for line in captured.get().splitlines()), default=0)


def _longest_word(text: str) -> int:
    return max((len(w) for w in text.split()), default=0)


def fit_table(table: SummaryTable, width: int) -> list[Any]:
    """The renderables showing ``table`` within ``width`` columns (see the module docstring for the order)."""
    title = Text(table.title, style="bold")
    n = len(table.columns)
    natural = [max([len(h), *(len(r[k]) for r in table.rows)]) for k, h in enumerate(table.columns)]
    wrapped = [max([_longest_word(h), *(len(r[k]) for r in table.rows)]) for k, h in enumerate(table.columns)]
    words = [max([_longest_word(h), *(_longest_word(r[k]) for r in table.rows)]) for k, h in enumerate(table.columns)]
    for widths, compact in ((natural, False), (wrapped, False), (natural, True), (wrapped, True), (words, True)):
        candidate = _rich_table(table.columns, table.rows, widths, compact)
        if _rendered_width(candidate) <= width:
            return [title, candidate]
    shortened = [k for k, h in enumerate(table.columns) if h in table.abbreviate]
    if shortened:
        fixed = sum(wrapped[k] for k in range(n) if k not in shortened)
        share = (width - 2 * (n - 1) - fixed) // len(shortened)
        if share >= MIN_ABBREVIATED:
            rows = [[abbreviate_middle(c, share) if k in shortened else c for k, c in enumerate(r)] for r in table.rows]
            widths = [max([_longest_word(h), *(len(r[k]) for r in rows)]) for k, h in enumerate(table.columns)]
            candidate = _rich_table(table.columns, rows, widths, compact=True)
            if _rendered_width(candidate) <= width:
                return [title, candidate]
    return [title, _row_blocks(table)]


def _rich_table(
    columns: Sequence[str], rows: Sequence[Sequence[str]], widths: Sequence[int], compact: bool = False
) -> Table:
    """Boxed, or ``compact``: no borders, two spaces between columns, a rule under the header."""
    out = Table(box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, padding=(0, 1, 0, 0)) if compact else Table()
    for header, w in zip(columns, widths, strict=True):
        # a fixed width no cell exceeds: cells stay on one line, a header wider than it wraps at its spaces
        out.add_column(escape(header), width=w, overflow="fold")
    for row in rows:
        out.add_row(*(escape(c) for c in row))
    return out


def _row_blocks(table: SummaryTable) -> Text:
    """One block per row: the first cell, then ``header: value`` per other column (nothing is shortened)."""
    pad = max((len(h) for h in table.columns[1:]), default=0)
    lines: list[str] = []
    for row in table.rows:
        lines.append(f"{table.columns[0]}: {row[0]}")
        lines.extend(f"  {h.ljust(pad)}  {c}" for h, c in zip(table.columns[1:], row[1:], strict=True))
    return Text("\n".join(lines))


def jsonable(value: Any) -> Any:
    """``value`` as JSON types: dataclasses and mappings as objects, paths as strings, NaN and inf as null."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist") and callable(value.tolist):  # numpy scalars and arrays
        return jsonable(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)


@dataclass
class Summary:
    """What a command reports when it is done: ``data`` for ``--json``, tables, lines and warnings for people."""

    data: dict[str, Any]
    tables: list[SummaryTable] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def table(self, title: str, columns: Sequence[str], rows: Sequence[Sequence[str]], **kw: Any) -> Summary:
        self.tables.append(SummaryTable(title, list(columns), [list(r) for r in rows], **kw))
        return self

    def line(self, text: str) -> Summary:
        self.lines.append(text)
        return self

    def emit(self, as_json: bool = False, console: Console | None = None) -> None:
        """On stdout: the JSON object (warnings also on stderr, so they stay visible), or tables and lines."""
        data = {**self.data, "warnings": list(self.warnings)}
        if as_json:
            sys.stdout.write(json.dumps(jsonable(data), indent=2) + "\n")
            sys.stdout.flush()
            for note in self.warnings:
                stderr_console.print(f"[yellow]warning:[/] {escape(note)}", highlight=False, soft_wrap=True)
            return
        console = console or stdout_console()
        for table in self.tables:
            for part in fit_table(table, console.width):
                console.print(part)
        for text in self.lines:
            console.print(escape(text), highlight=False, soft_wrap=True)
        for note in self.warnings:
            # wrapped at spaces to the width (a warning is prose; soft_wrap would run it past 80 columns)
            console.print(f"[yellow]warning:[/] {escape(note)}", highlight=False, soft_wrap=False)


__all__ = ["Summary", "SummaryTable", "abbreviate_middle", "fit_table", "jsonable", "stdout_console"]
