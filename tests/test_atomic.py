"""data_schema.atomic: the one all-or-nothing replace of stores, bag folders and report folders."""

from __future__ import annotations

from pathlib import Path

import pytest

from data_schema.atomic import atomic_directory, atomic_write_text, replace_directory


class Refused(Exception):
    """A caller's own error, raised by its ``refuse`` check."""


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name or ".old-" in p.name)


def _old_output(tmp_path: Path) -> Path:
    dest = tmp_path / "out"
    dest.mkdir()
    (dest / "old.txt").write_text("old")
    return dest


def test_success_replaces_the_old_output_whole(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    with atomic_directory(dest) as tmp:
        assert tmp.parent == dest.parent and tmp.name.startswith(".out.tmp-")  # a hidden sibling: one rename
        assert tmp.is_dir() and not any(tmp.iterdir())
        assert (dest / "old.txt").read_text() == "old"  # untouched while the new output is written
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in dest.iterdir()) == ["new.txt"]  # nothing of the old output is kept
    assert _leftovers(tmp_path) == []


def test_a_missing_destination_and_its_parents_are_created(tmp_path: Path) -> None:
    dest = tmp_path / "a" / "b" / "report"
    with atomic_directory(dest) as tmp:
        (tmp / "x.json").write_text("{}")
    assert (dest / "x.json").read_text() == "{}"
    assert _leftovers(dest.parent) == []


def test_an_exception_leaves_the_old_output_and_no_temporary(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    with pytest.raises(RuntimeError, match="half written"), atomic_directory(dest) as tmp:
        (tmp / "new.txt").write_text("partial")
        raise RuntimeError("half written")
    assert sorted(p.name for p in dest.iterdir()) == ["old.txt"]
    assert (dest / "old.txt").read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_an_exception_with_no_earlier_output_leaves_nothing(tmp_path: Path) -> None:
    dest = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt), atomic_directory(dest) as tmp:
        (tmp / "new.txt").write_text("partial")
        raise KeyboardInterrupt  # not only Exception: an interrupted run cleans up too
    assert list(tmp_path.iterdir()) == []


def test_refusal_runs_first_and_touches_nothing(tmp_path: Path) -> None:
    dest = tmp_path / "parent" / "mine"
    seen: list[Path] = []

    def refuse(path: Path) -> None:
        seen.append(path)
        raise Refused(f"refusing to replace {path}")

    with pytest.raises(Refused, match="refusing to replace"), atomic_directory(str(dest), refuse=refuse):
        pytest.fail("the block must not run when refused")
    assert seen == [dest]  # called with the destination as a Path
    assert list(tmp_path.iterdir()) == []  # not even the parent folder was created


def test_a_refuse_check_that_passes_lets_the_write_happen(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    with atomic_directory(dest, refuse=lambda path: None) as tmp:
        (tmp / "new.txt").write_text("new")
    assert (dest / "new.txt").read_text() == "new" and not (dest / "old.txt").exists()


def test_replace_directory_moves_a_finished_folder_over_another(tmp_path: Path) -> None:
    dest = _old_output(tmp_path)
    new = tmp_path / "staged"
    new.mkdir()
    (new / "new.txt").write_text("new")
    replace_directory(new, dest)
    assert not new.exists() and sorted(p.name for p in dest.iterdir()) == ["new.txt"]
    assert _leftovers(tmp_path) == []


def test_atomic_write_text_replaces_a_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "metrics.json"
    path.write_text("old")
    atomic_write_text(path, "new\n")
    assert path.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
