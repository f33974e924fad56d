"""A croptrail bug surfaces as a bug: the traceback, a request to report it, and exit code 1;
croptrail's own errors stay one paragraph with exit code 2 and no traceback."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

import stages.sequences
from data_schema.store import software_version
from pipeline.cli import app
from stages.sequences import SequencesError


def _sequences(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, raises: BaseException) -> tuple[int, str]:
    """``croptrail sequences`` whose stage raises ``raises``: (exit code, everything printed)."""

    def broken(config: object, ctx: object = None) -> None:
        raise raises

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(stages.sequences, "run", broken)
    args = ["sequences", "--raw", "raw.zarr", "--out", "sequences.zarr"]
    result = CliRunner().invoke(app, args, env={"COLUMNS": "400"})
    return result.exit_code, result.output


def test_an_unexpected_exception_is_reported_as_a_bug_with_its_traceback(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    code, output = _sequences(tmp_path, monkeypatch, RuntimeError("an invariant croptrail broke"))
    assert code == 1, output
    assert "Traceback (most recent call last)" in output and "RuntimeError: an invariant croptrail broke" in output
    text = " ".join(output.split())
    assert (
        f"this is a bug in croptrail {software_version()}; please report it with the command and the traceback" in text
    )


def test_a_croptrail_error_is_one_paragraph_and_exit_2(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    code, output = _sequences(tmp_path, monkeypatch, SequencesError("raw.zarr holds no recording; run extract"))
    assert code == 2, output
    assert "error: raw.zarr holds no recording; run extract" in " ".join(output.split())
    assert "Traceback" not in output and "this is a bug" not in output


@pytest.mark.parametrize("code", [0, 3])
def test_a_typer_exit_inside_a_command_is_its_exit_code_not_a_bug(
    code: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import typer

    exit_code, output = _sequences(tmp_path, monkeypatch, typer.Exit(code))  # typer's Exit is not click's
    assert exit_code == code, output
    assert "this is a bug" not in output and "Traceback" not in output


def test_an_error_before_any_commit_says_once_that_nothing_was_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    code, output = _sequences(tmp_path, monkeypatch, SequencesError("raw.zarr holds no recording; run extract."))
    assert code == 2, output
    text = " ".join(output.split())
    assert text.count("Nothing was written.") == 1 and "run extract. Nothing was written." in text


def test_an_error_after_a_committed_output_names_what_was_written_instead(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from data_schema.storage.atomic import atomic_write_text

    def writes_then_fails(config: object, ctx: object = None) -> None:
        atomic_write_text(tmp_path / "first.json", "{}")  # committed whole
        raise SequencesError("the second output cannot be made.")

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(stages.sequences, "run", writes_then_fails)
    for _ in range(2):  # each command counts its own commits: the second run names the file once, not twice
        result = CliRunner().invoke(app, ["sequences", "--raw", "raw.zarr", "--out", "s.zarr"], env={"COLUMNS": "400"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2, result.output
    assert "Nothing was written" not in text
    assert f"Written before the error (complete): {tmp_path / 'first.json'}." in text
    assert text.count("first.json") == 1


def test_a_committed_temporary_removed_before_the_error_is_not_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stage that extracts into a temporary store and removes it (predict --bag) wrote nothing of its own."""
    from data_schema.storage.atomic import atomic_write_text

    def writes_a_temporary_then_fails(config: object, ctx: object = None) -> None:
        temporary = tmp_path / "scratch.json"
        atomic_write_text(temporary, "{}")
        temporary.unlink()
        raise SequencesError("the model cannot read this store (params predict.size)")

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(stages.sequences, "run", writes_a_temporary_then_fails)
    result = CliRunner().invoke(app, ["sequences", "--raw", "raw.zarr", "--out", "s.zarr"], env={"COLUMNS": "400"})
    text = " ".join(result.output.split())
    assert "(params predict.size). Nothing was written." in text and "scratch.json" not in text
