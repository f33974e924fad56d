"""The README's promises: the two commands first, CI running exactly the test command, the contract tables."""

from __future__ import annotations

from pathlib import Path

from data_schema.docs import all_specs_markdown

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_first_lines_give_the_two_commands() -> None:
    head = "\n".join(README.splitlines()[:6])
    assert "make run" in head and "make test" in head


def test_ci_runs_the_readme_test_command_and_nothing_else() -> None:
    commands = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line and not line.startswith(("#", "set ", "cd "))]
    assert commands == ["make test"]


def test_readme_store_tables_match_the_data_contract() -> None:
    start = README.index("<!-- contract:")
    body = README[README.index("\n", start) + 1 : README.index("<!-- /contract -->")].strip()
    assert body == all_specs_markdown().strip(), "README tables are stale: paste `python -m data_schema.docs`"
