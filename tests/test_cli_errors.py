"""Errors that name what the user typed: the flag and its value, the part of an experiment name
that is wrong, no validation-library prefix, and nothing written; extract's output says "color" as its key does."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.cli import app

ROOT = Path(__file__).resolve().parents[1]


def _fails(args: list[str], folder: Path) -> str:
    """The one-paragraph error of ``croptrail ARGS`` run in ``folder`` (exit 2, nothing written there)."""
    before = sorted(folder.rglob("*"))
    result = CliRunner().invoke(app, args, env={"COLUMNS": "400"})
    assert result.exit_code == 2, result.output
    assert sorted(folder.rglob("*")) == before, "an error left files behind"
    text = " ".join(result.output.split())
    assert "Value error" not in text and "Traceback" not in text
    return text


@pytest.fixture
def folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.chdir(tmp_path)  # no params.yaml: every default; outputs would land here
    (tmp_path / "x.bag").write_bytes(b"")
    return tmp_path


def test_a_bad_flag_value_names_the_flag_not_the_params_key(folder: Path) -> None:
    text = _fails(["extract", "x.bag", "--out", "raw.zarr", "--stamps", "foo"], folder)
    assert "--stamps: 'foo' is not one of header, receive" in text
    assert "extract.stamps" not in text and "command line" not in text


def test_the_params_file_error_keeps_naming_the_key_and_the_file(folder: Path) -> None:
    (folder / "p.yaml").write_text("extract:\n  stamps: foo\n")
    text = _fails(["extract", "x.bag", "--out", "raw.zarr", "--params", "p.yaml"], folder)
    assert "'extract.stamps' in p.yaml: 'foo' is not one of header, receive" in text


def test_a_section_check_names_the_flag_typed_without_pydantic_prefix(folder: Path) -> None:
    text = _fails(["simulate", "--width", "100", "--out", "bags"], folder)
    assert "simulate parameters (from --out bags, --width 100): width 100 is not supported" in text


def test_a_params_key_typo_gets_did_you_mean(folder: Path) -> None:
    (folder / "p.yaml").write_text("extract:\n  depth_scal: 5000\n  topics:\n    colour: /rgb\n")
    text = _fails(["extract", "x.bag", "--out", "raw.zarr", "--params", "p.yaml"], folder)
    assert "unknown key 'extract.depth_scal' in p.yaml (did you mean 'extract.depth_scale'?)" in text
    assert "unknown key 'extract.topics.colour' in p.yaml (did you mean 'extract.topics.color'?)" in text


def test_an_odometry_typo_in_the_experiment_is_named(folder: Path) -> None:
    text = _fails(["train", "--experiment", "st-atte-random-refind"], folder)
    assert "the odometry 'refind' is unknown (did you mean 'refined', st-atte-random-refined?)" in text
    assert "no store" not in text  # told before any store is looked for


def test_an_experiment_without_spacing_shows_the_full_form(folder: Path) -> None:
    text = _fails(["train", "--experiment", "st-atte"], folder)
    assert "names a model but no spacing mode: write st-atte-<spacing>-<odometry>, e.g. st-atte-random-refined" in text
    assert "does not start with a model name" not in text


def test_evaluate_names_an_unknown_model_instead_of_suggesting_training_it(folder: Path) -> None:
    text = _fails(["evaluate", "--experiments", "foo-random"], folder)
    assert "--experiments: experiment 'foo-random' does not start with a model name: 'foo' is not a model name" in text
    assert "croptrail train" not in text


def _strings(path: Path) -> list[tuple[int, str]]:
    """The string literals of a module that are not docstrings (what it may print or raise)."""
    tree = ast.parse(path.read_text())
    docs = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Module | ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    return [
        (node.lineno, node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs
    ]


def test_extract_says_color_as_its_params_key_does() -> None:
    """The role and key are ``color`` (extract.topics.color): extract's messages and summary say the same."""
    paths = [*sorted((ROOT / "stages" / "extract").glob("*.py")), ROOT / "pipeline" / "cli_extract.py"]
    found = [f"{p.relative_to(ROOT)}:{line}" for p in paths for line, text in _strings(p) if "colour" in text.lower()]
    assert not found, found
    assert len(paths) > 5  # the scan reads the stage's modules
