"""``croptrail <command> --help`` at 80 columns: no type noise on flags, nothing cut, every
default shown, the two worker flags told apart."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from pipeline.cli import COMMANDS, app

NAMES = [command.__name__ for command in COMMANDS]
#: typer's type labels, which read as if a flag took a value (``--json <bool>``)
TYPE_NOISE = re.compile(r"<(bool|str|int|float|path|list\[[^\]]*\])>")


def _help(name: str, columns: int = 80) -> str:
    result = CliRunner().invoke(app, [name, "--help"], env={"COLUMNS": str(columns), "NO_COLOR": "1"})
    assert result.exit_code == 0, result.output
    return result.output


def _expected_defaults(name: str) -> int:
    """The parameters that have a default to show: every visible option but --help and plain off-flags (a flag
    without a --no- form is off unless given), and arguments that declare one."""
    command = typer.main.get_command(app).commands[name]  # type: ignore[attr-defined]  # a group's commands
    count = 0
    for param in command.params:
        if getattr(param, "hidden", False):
            continue
        if param.param_type_name == "argument":
            count += isinstance(param.show_default, str)
        elif not (param.is_flag and not param.secondary_opts):
            count += 1
    return count


@pytest.fixture(scope="module")
def helps() -> dict[str, str]:
    return {name: _help(name) for name in NAMES}


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_help_at_80_columns_has_no_type_noise_no_cut_word_and_every_default(name: str, helps: dict[str, str]) -> None:
    text = helps[name]
    assert not TYPE_NOISE.search(text), TYPE_NOISE.search(text)
    assert "…" not in text
    assert max(len(line) for line in text.splitlines()) <= 80
    assert text.count("[default:") == _expected_defaults(name), text


def test_expected_defaults_counts_something() -> None:
    """The count above must be able to fail: train has dozens of options with defaults, info none."""
    assert _expected_defaults("train") > 30
    assert _expected_defaults("info") == 0


def test_params_defaults_come_from_the_stage_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Outside a project (no ./params.yaml) --help shows the stage config's defaults."""
    monkeypatch.chdir(tmp_path)
    flat = {
        name: " ".join(_help(name).replace("│", " ").split()) for name in ("extract", "simulate", "refine", "train")
    }
    assert "[default: params extract.stamps = header]" in flat["extract"]
    assert "[default: params simulate.format = ros1]" in flat["simulate"]  # --format sets key 'format'
    assert "[default: params refine.kiss_icp.enabled = true]" in flat["refine"]  # a nested key
    assert "[default: params refine.raw; unset: data/<preset>/raw.zarr]" in flat["refine"]  # the layout rule
    assert "[default: params train.num_workers = 1]" in flat["train"]  # the code's default is params.yaml's
    assert "[default: ./params.yaml if present]" in flat["train"]  # a rule, without typer's parentheses
    assert "from ./params.yaml" not in flat["train"]


def test_help_shows_the_effective_default_of_the_params_file_here(helps: dict[str, str]) -> None:
    """In the repository, ./params.yaml sets train.size [64, 48] and train.num_workers 1: --help shows those, and
    says where they come from; keys it does not set keep the config's default."""
    flat = {name: " ".join(text.replace("│", " ").split()) for name, text in helps.items()}
    assert "[default: params train.size = [64, 48] (from ./params.yaml)]" in flat["train"]
    assert "[default: params train.num_workers = 1 (from ./params.yaml)]" in flat["train"]
    assert "[default: params extract.stamps = header (from ./params.yaml)]" in flat["extract"]
    assert "[default: params refine.kiss_icp.enabled = true]" in flat["refine"]  # commented out in params.yaml


def test_switches_take_one_narrow_name_column(helps: dict[str, str]) -> None:
    """--x and --no-x share one cell (``--[no-]x``): one long switch no longer widens the name column of every row
    to ~45 of 80 characters, so the help column holds a whole path."""
    train = helps["train"]
    assert "--[no-]channels-last" in train and "--no-channels-last" not in train
    experiment = next(line for line in train.splitlines() if "--experiment" in line)
    assert experiment.index("NAME") <= 26, experiment
    lines = [line.strip("│ ") for line in train.splitlines()]
    assert "data/<preset>/sequences.zarr]" in " ".join(lines)  # not folded mid-word
    assert any(line.startswith("[default: data/<preset>/registration.zarr") for line in lines)  # its own line


@pytest.mark.parametrize("name", NAMES)
def test_no_default_reads_as_a_bare_null(name: str, helps: dict[str, str]) -> None:
    """An unset key says what unset means (``unset: all``, ``not set``), never ``= null``."""
    flat = " ".join(helps[name].replace("│", " ").split())
    assert "= null" not in flat


def test_flags_show_no_type_and_valued_options_a_metavar(helps: dict[str, str]) -> None:
    info = helps["info"]
    assert re.search(r"--json +Print one JSON", info)  # no type column for a flag
    assert "STORE" in info
    train = helps["train"]
    assert re.search(r"--size +WxH ", train)
    assert re.search(r"--raw +PATH ", train)
    assert re.search(r"--seed +N ", train)


def test_loader_workers_and_workers_are_told_apart(helps: dict[str, str]) -> None:
    train = " ".join(helps["train"].replace("│", " ").split())
    assert "--loader-workers N torch DataLoader worker processes" in train
    assert "--num-workers" not in train  # the old name is a hidden alias
    extract = " ".join(helps["extract"].replace("│", " ").split())
    assert "process pool" in extract and "--loader-workers" in extract


def test_the_old_num_workers_flag_still_works_and_says_its_new_name(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["train", "--num-workers", "99"], env={"COLUMNS": "200"})
    assert result.exit_code == 2
    assert "--num-workers is now --loader-workers" in result.output
    assert "--loader-workers: Input should be less than or equal to 64 (got 99)" in result.output
