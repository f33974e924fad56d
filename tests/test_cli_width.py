"""Summaries fit 80 columns (piped output) without cutting a name or breaking a value mid-word."""

from __future__ import annotations

import io
import json
import re
import shutil

import pytest
from rich.console import Console
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.summary import Summary, SummaryTable, abbreviate_middle, fit_table

EXTRACT_COLUMNS = ("recording", "frames", "labelled", "dropped", "color Hz", "jitter ms", "odom coverage", "IMU", "GT")
DEFAULT_RUN_ROW = ["field_0000_003", "180/180", "18", "0", "14.99", "2.18", "100.0 %", "2400", "yes"]


def render(table: SummaryTable, width: int = 80) -> str:
    console = Console(file=io.StringIO(), width=width, color_system=None)
    for part in fit_table(table, width):
        console.print(part)
    return console.file.getvalue()  # type: ignore[attr-defined]  # a StringIO, given above


def words_whole(out: str, cells: list[str]) -> None:
    """Every line within 80 columns and every word of every cell on one line somewhere."""
    assert max(len(line) for line in out.splitlines()) <= 80, out
    for cell in cells:
        for word in cell.split():
            assert re.search(rf"(?<![\w/]){re.escape(word)}(?![\w/])", out), (word, out)


@pytest.mark.parametrize("recordings", [1, 4, 7])
def test_the_extract_table_of_the_default_run_fits_80_columns_with_whole_names(recordings):
    rows = [[f"field_0000_{k:03d}", *DEFAULT_RUN_ROW[1:]] for k in range(recordings)]
    out = render(SummaryTable("extracted", EXTRACT_COLUMNS, rows))
    words_whole(out, [c for r in rows for c in r])
    assert "…" not in out


def test_too_wide_tables_become_row_blocks_and_abbreviation_keeps_the_tail():
    long = ["/a/very/long/path/to/recordings/of/the/husky/robot/in/field/three/run_0042.bag"]
    table = SummaryTable("bags", ("bag", "frames"), [[long[0], "180"]])
    out = render(table, 40)  # not abbreviable: the row-block layout prints the whole path
    assert long[0] in out.replace("\n", "")
    abbreviated = render(SummaryTable("bags", ("bag", "frames"), [[long[0], "180"]], frozenset({"bag"})), 40)
    assert "run_0042.bag" in abbreviated and "…" in abbreviated and max(map(len, abbreviated.splitlines())) <= 40
    assert abbreviate_middle("/husky_velocity_controller/odom", 20).endswith("/odom")
    assert abbreviate_middle("field_0000_003", 20) == "field_0000_003"


def test_summary_json_is_one_object_on_stdout(capsys):
    Summary({"command": "x", "value": float("nan")}, warnings=["careful"]).table("t", ("a",), [["1"]]).emit(True)
    out, err = capsys.readouterr()
    assert json.loads(out) == {"command": "x", "value": None, "warnings": ["careful"]}
    assert "careful" in err


@pytest.mark.slow
def test_cli_summaries_at_80_columns_on_stdout(simulated_bag, tmp_path, monkeypatch):
    """extract and info, piped at COLUMNS=80: full recording names, whole values, the summary on stdout."""
    monkeypatch.setenv("COLUMNS", "80")
    bags = tmp_path / "bags"
    bags.mkdir()
    for name in ("field_0000_002.bag", "field_0000_003.bag"):
        shutil.copy(simulated_bag("ros1"), bags / name)
    shutil.copy(simulated_bag("ros1").parent / "simulation.json", bags)
    cli = CliRunner()
    out = tmp_path / "raw.zarr"
    result = cli.invoke(app, ["extract", str(bags), "--out", str(out), "--workers", "1"])
    assert result.exit_code == 0, result.output
    words_whole(result.stdout, ["field_0000_002", "field_0000_003", "100.0 %", "yes"])
    assert "extracted 2 recording(s)" in result.stdout and "extracted" not in result.stderr
    info = cli.invoke(app, ["info", str(out)])
    assert info.exit_code == 0, info.output
    words_whole(info.stdout, ["imu/linear_acceleration", "float64", "channel", "wheel/twist_covariance"])
    as_json = cli.invoke(app, ["extract", str(bags), "--out", str(out), "--workers", "1", "--json"])
    data = json.loads(as_json.stdout)
    assert [r["name"] for r in data["recordings"]] == ["field_0000_002", "field_0000_003"]
    assert data["replaced"]["recordings"] == ["field_0000_002", "field_0000_003"] and data["replaced"]["dropped"] == []
