"""``croptrail --help / --version / info``: summaries for people and JSON for scripts, clean errors."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zarr
from conftest import FIRST_GROUP, FRAMES, HEIGHT, WIDTH, set_root_meta, write_raw
from typer.testing import CliRunner

from data_schema import SCHEMA_VERSIONS, SPECS
from data_schema.store import size_on_disk, software_version
from pipeline.cli import app

CROPTRAIL = Path(sys.executable).with_name("croptrail")


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


def assert_clean_error(result, *fragments: str) -> None:
    """Exit code 2, one paragraph on stderr naming the problem, nothing on stdout, no traceback."""
    assert result.exit_code == 2, result.output
    err = result.stderr.strip()
    assert err.startswith("error: ")
    assert "\n" not in err, f"more than one line: {err!r}"
    assert "Traceback" not in result.output
    assert result.stdout == ""
    for fragment in fragments:
        assert fragment in err


def test_help_lists_the_commands(runner):
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "info" in result.stdout
    assert "Validate a croptrail store" in result.stdout


def test_no_arguments_shows_help(runner):
    result = runner.invoke(app, [])
    assert "Usage" in result.output and "info" in result.output


def test_version(runner):
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"croptrail {software_version()}"
    assert software_version() != "0+unknown"  # the package is installed


@pytest.mark.parametrize("kind", sorted(SPECS))
def test_info_summarises_each_kind(runner, make_store, kind):
    path = make_store(kind)
    result = runner.invoke(app, ["info", str(path)], env={"COLUMNS": "120"})
    assert result.exit_code == 0, result.output
    out = result.stdout
    header = " ".join(out.split())  # the header line may wrap at the terminal width
    assert f"croptrail {kind} store, schema version {SCHEMA_VERSIONS[kind]}" in header
    assert FIRST_GROUP[kind] in out
    for spec in SPECS[kind].arrays:
        if spec.required:
            assert spec.path in out


def test_info_raw_mentions_recordings_and_arrays_at_80_columns(runner, make_store):
    path = make_store("raw")
    result = runner.invoke(app, ["info", str(path)], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    out = result.stdout
    assert "croptrail raw store, schema version 2" in " ".join(out.split())
    assert f"recording rec0 ({FRAMES} frames)" in out
    for name in ("stamp_ns", "rgb", "depth", "label", "labeled", "wheel_pose", "wheel/stamp_ns", "wheel/pose"):
        assert re.search(rf"(?<!\S){re.escape(name)}(?!\S)", out), name  # whole names, never cut to an ellipsis
    assert "…" not in out
    assert "class_names" in out


def test_info_json(runner, make_store):
    path = make_store("raw")
    result = runner.invoke(app, ["info", "--json", str(path)])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["kind"] == "raw"
    assert summary["version"] == SCHEMA_VERSIONS["raw"]
    assert summary["software"] == software_version()
    assert summary["size_bytes"] == size_on_disk(str(path)) > 0
    group = summary["groups"]["rec0"]
    assert group["frames"] == FRAMES
    rgb = group["arrays"]["rgb"]
    assert rgb == {
        "dims": ["frame", "y", "x", "channel"],
        "shape": [FRAMES, HEIGHT, WIDTH, 3],
        "dtype": "uint8",
        "chunks": [1, HEIGHT, WIDTH, 3],
        "shards": [FRAMES, HEIGHT, WIDTH, 3],
        "units": None,
    }
    assert group["arrays"]["depth"]["units"] == "mm"
    assert group["arrays"]["wheel/pose"]["dims"] == ["wheel_sample", "pose_row", "pose_col"]
    assert group["arrays"]["stamp_ns"]["shards"] is None
    assert group["attrs"]["image_size"] == [WIDTH, HEIGHT]


def test_info_json_registration(runner, make_store):
    result = runner.invoke(app, ["info", "--json", str(make_store("registration"))])
    summary = json.loads(result.stdout)
    assert list(summary["groups"]) == ["wheel/regular"]
    assert summary["levels"] == ["source", "spacing"]
    assert summary["groups"]["wheel/regular"]["arrays"]["shift"]["dtype"] == "int16"  # fixed point, see spec.py


# ------------------------------------------------------------------------------------------- errors


def test_info_missing_path(runner, tmp_path):
    assert_clean_error(
        runner.invoke(app, ["info", str(tmp_path / "nothing.zarr")]), "nothing.zarr: the path does not exist"
    )


def test_info_plain_folder(runner, tmp_path):
    (tmp_path / "folder").mkdir()
    assert_clean_error(runner.invoke(app, ["info", str(tmp_path / "folder")]), "is not a zarr v3 store")


def test_info_plain_zarr(runner, tmp_path):
    zarr.open_group(str(tmp_path / "plain.zarr"), mode="w", zarr_format=3)
    assert_clean_error(runner.invoke(app, ["info", str(tmp_path / "plain.zarr")]), "not a croptrail store")


def test_info_newer_version(runner, raw_store):
    set_root_meta(raw_store, version=99)
    assert_clean_error(runner.invoke(app, ["info", str(raw_store)]), "schema version 99", "Upgrade croptrail")


def test_info_missing_array(runner, raw_store):
    shutil.rmtree(raw_store / "rec0" / "depth")
    assert_clean_error(
        runner.invoke(app, ["info", "--json", str(raw_store)]),
        "the required array 'depth' is missing",
        "croptrail extract",
    )


def test_info_damaged_metadata(runner, raw_store):
    (raw_store / "rec0" / "labeled" / "zarr.json").write_text("][")
    assert_clean_error(runner.invoke(app, ["info", str(raw_store)]), "cannot read the array 'labeled'", "damaged")


def test_error_message_keeps_square_brackets(runner, tmp_path):
    # Paths and messages are printed literally, never parsed as rich markup.
    odd = tmp_path / "[bold]" / "[/x]data"
    assert_clean_error(runner.invoke(app, ["info", str(odd)]), f"no store at {odd}")


# ----------------------------------------------------------------------------- the installed command


@pytest.mark.slow
def test_installed_command(make_store, tmp_path):
    assert CROPTRAIL.exists(), f"croptrail is not installed next to {sys.executable}"
    env = {**os.environ, "COLUMNS": "100", "NO_COLOR": "1"}
    version = subprocess.run([str(CROPTRAIL), "--version"], capture_output=True, text=True, env=env, timeout=60)
    assert version.returncode == 0, version.stderr
    assert version.stdout.strip() == f"croptrail {software_version()}"

    path = make_store("poses")
    info = subprocess.run([str(CROPTRAIL), "info", str(path)], capture_output=True, text=True, env=env, timeout=60)
    assert info.returncode == 0, info.stderr
    assert "poses store" in info.stdout and "rec0" in info.stdout and "pair/fitness" in info.stdout

    broken = subprocess.run(
        [str(CROPTRAIL), "info", str(tmp_path / "missing.zarr")], capture_output=True, text=True, env=env, timeout=60
    )
    assert broken.returncode == 2
    assert broken.stdout == ""
    assert broken.stderr.startswith("error: no store at") and "Traceback" not in broken.stderr


def test_info_of_many_recordings_is_one_block_per_array(runner, tmp_path):
    """Arrays are listed once across recordings (sizes as ranges), each recording once; the
    per-recording tables with --recordings."""
    names = ("rec_a", "rec_b", "rec_c", "rec_d")
    path = write_raw(tmp_path / "raw.zarr", recordings=names, frames=12)
    short = runner.invoke(app, ["info", str(path)], env={"COLUMNS": "80"})
    full = runner.invoke(app, ["info", str(path), "--recordings"], env={"COLUMNS": "80"})
    assert short.exit_code == 0 and full.exit_code == 0, short.output + full.output
    lines, long_lines = short.stdout.splitlines(), full.stdout.splitlines()
    assert len(lines) * 2 < len(long_lines), (len(lines), len(long_lines))
    assert max(len(line) for line in lines) <= 80
    for name in names:
        assert sum(name in line for line in lines) == 1, name
    rgb_rows = [line for line in lines if re.search(r"(?<!\S)rgb(?!\S)", line)]
    assert len(rgb_rows) == 1 and "12x24x32x3" in rgb_rows[0]
    assert "class_names" in short.stdout
