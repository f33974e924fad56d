"""The README's and the docs' promises: the two commands first, CI running exactly the test command, the contract
tables and examples current, a README short enough to read, and no link that leads nowhere."""

from __future__ import annotations

from pathlib import Path

import pytest

from data_schema.docs import all_specs_markdown

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
#: The page with the data contract's tables and the reuse examples (docs/, built by mkdocs).
CONTRACT = (ROOT / "docs" / "data-contract.md").read_text()


def test_first_lines_give_the_two_commands() -> None:
    head = "\n".join(README.splitlines()[:6])
    assert "make run" in head and "make test" in head


def test_ci_runs_the_check_then_the_readme_test_command_and_nothing_else() -> None:
    """CI = lint and types (``make check``), then exactly the README's test command."""
    commands = [
        line
        for line in (ROOT / ".ci" / "run").read_text().splitlines()
        if line and not line.startswith(("#", "set ", "cd "))
    ]
    assert commands == ["make check", "make test"]
    assert "make test" in README.split("\n## ", 1)[0], "the README's first lines must give the test command"


def test_the_store_tables_match_the_data_contract() -> None:
    start = CONTRACT.index("<!-- contract:")
    body = CONTRACT[CONTRACT.index("\n", start) + 1 : CONTRACT.index("<!-- /contract -->")].strip()
    assert body == all_specs_markdown().strip(), (
        "docs/data-contract.md tables are stale: python -m data_schema.docs --update docs/data-contract.md"
    )


def _example(name: str) -> str:
    start = CONTRACT.index(f"<!-- example: {name} -->")
    body = CONTRACT.index("```python", start) + len("```python")
    return CONTRACT[body : CONTRACT.index("```", body)]


def test_the_readme_is_short_and_its_lines_are_readable() -> None:
    lines = README.splitlines()
    assert len(lines) <= 250, f"README.md is {len(lines)} lines: put the detail in docs/ and link it"
    long = [k + 1 for k, line in enumerate(lines) if len(line) > 250 and not line.startswith("|")]
    assert not long, f"README.md lines {long} are longer than 250 characters"


def _links(text: str) -> list[str]:
    import re

    inside = re.sub(r"```.*?```", "", text, flags=re.S)  # code blocks hold no links
    return re.findall(r"\]\(([^)\s]+)\)", inside)


def test_no_link_in_the_readme_or_the_docs_leads_nowhere() -> None:
    """Relative links to files (and to headings of markdown files) resolve; mkdocs --strict checks the site too."""
    import re

    def anchors(page: Path) -> set[str]:
        titles = re.findall(r"^#+ (.+)$", re.sub(r"```.*?```", "", page.read_text(), flags=re.S), flags=re.M)
        return {re.sub(r"[^\w\- ]", "", t).strip().lower().replace(" ", "-") for t in titles}

    broken = []
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for link in _links(page.read_text()):
            if re.match(r"^[a-z]+:", link):
                continue
            path, _, anchor = link.partition("#")
            target = (page.parent / path).resolve() if path else page
            if not target.exists():
                broken.append(f"{page.relative_to(ROOT)}: {link}")
            elif anchor and target.suffix == ".md" and anchor not in anchors(target):
                broken.append(f"{page.relative_to(ROOT)}: {link} (no heading #{anchor})")
    assert not broken, "\n".join(broken)


@pytest.mark.slow
def test_readme_reuse_examples_run_against_real_stores(registration_sim, tmp_path, capsys) -> None:
    """The data contract page's xarray and torch snippets, run as written, with the paths pointed at tiny stores."""
    from reg_helpers import write_poses_from_raw

    from stages.register import RegisterConfig
    from stages.register import run as register
    from stages.sequences import SequencesConfig, SplitConfig
    from stages.sequences import run as sequences

    raw = registration_sim
    poses = write_poses_from_raw(raw, tmp_path / "poses.zarr")
    seqs, reg = tmp_path / "sequences.zarr", tmp_path / "registration.zarr"
    sequences(
        SequencesConfig(raw=str(raw), out=str(seqs), splits=SplitConfig(counts={"train": "rest", "val": 0, "eval": 0}))
    )
    register(
        RegisterConfig(raw=str(raw), poses=str(poses), sequences=str(seqs), out=str(reg), sources=["refined"]),
    )
    paths = {
        "data/field/raw.zarr": str(raw),
        "data/field/sequences.zarr": str(seqs),
        "data/field/registration.zarr": str(reg),
        "data/field/poses.zarr": str(poses),
    }
    for name in ("xarray", "torch", "typed", "xarray-registration", "xarray-poses-sequences"):
        code = _example(name)
        for old, new in paths.items():
            needed = {
                "xarray": ["raw"],
                "torch": ["raw", "sequences", "registration"],
                "typed": ["raw", "sequences"],
                "xarray-poses-sequences": ["poses", "sequences"],
            }
            assert old in code or not any(f"/{store}.zarr" in old for store in needed.get(name, ["registration"]))
            code = code.replace(old, new)
        exec(compile(code, f"docs example {name}", "exec"), {"__name__": "readme_example"})
    printed = capsys.readouterr().out.splitlines()
    assert "'frame': 15" in printed[0] and "mm" in printed[0] and "crop" in printed[0]
    assert printed[1].startswith(
        "torch.Size([2, 5, 3, 96, 128]) torch.Size([2, 96, 128]) torch.Size([2, 4, 240, 320, 2])"
    )
    assert printed[2].startswith("320 240 ['background', 'crop', 'weed'] ['train', 'val', 'eval']"), printed[2]
    # decoded by xarray itself: float64 px, the fixed-point step of 320x240 (1/64 px) in .encoding, NaN = invalid
    assert printed[3] == "float64 0.015625 (240, 320, 2) True True", printed[3]
    # 15 frames, 14 consecutive pairs all refined (the helper's poses), 5-frame samples ending on labelled frames
    assert printed[4].startswith("(15, 3) 14 14 field_0000_000 5 ("), printed[4]


@pytest.mark.slow
def test_readme_own_bags_chain_runs_as_written(tmp_path, monkeypatch) -> None:
    """The "Your own bags" commands, run line by line as written on tiny simulated glasshouse
    bags in ``my_bags/``, with a tiny ./params.yaml in the working folder (as a user's own params would be)."""
    import shlex

    from typer.testing import CliRunner

    from pipeline.cli import app
    from stages.simulate import SimulateConfig
    from stages.simulate import run as simulate

    start = README.index("<!-- example: own-bags -->")
    body = README.index("```sh", start) + len("```sh")
    lines = [line for line in README[body : README.index("```", body)].splitlines() if line.strip()]
    monkeypatch.chdir(tmp_path)
    simulate(
        SimulateConfig.model_validate(
            {"preset": "glasshouse", "out": "my_bags", "recordings": 3, "duration": 1.0, "width": 128, "height": 96,
             "fps": 15.0, "label_every": 5}
        )
    )  # fmt: skip
    (tmp_path / "params.yaml").write_text(
        "refine: {kiss_icp: {enabled: false}}\n"
        "train: {size: [64, 48], width: 0.0625, steps: 2, val_every_steps: 1, batch_size: 2, threads: 1}\n"
        "evaluate: {panels: 1, bootstrap: 50}\n"
        "predict: {threads: 1}\n"
    )
    assert lines[0].startswith("export PATH=")
    for line in lines[1:]:
        words = shlex.split(line)
        assert words[0] == "croptrail", line
        result = CliRunner().invoke(app, words[1:])
        assert result.exit_code == 0, f"{line}\n{result.output}"
    assert (tmp_path / "ckpt" / "st-atte-random-refined" / "seed0" / "model.json").is_file()
    assert (tmp_path / "reports" / "mine" / "claims.md").is_file() and (
        tmp_path / "stores" / "predictions.zarr"
    ).exists()
    meta = (tmp_path / "ckpt" / "unet-random" / "seed0" / "model.json").read_text()
    assert '"preset": "glasshouse"' in meta  # taken from the store, not the default field
