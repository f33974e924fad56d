"""Command-line options derived from the stage configs: a parameter is declared once, as a config field
(``stages.options.option``), and its flag, help, default, parsing and error name follow from that declaration."""

from __future__ import annotations

from typing import Any, Literal

import pytest
import typer
from pydantic import BaseModel, ConfigDict, ValidationError
from typer.testing import CliRunner

from pipeline.cli import COMMANDS, app
from pipeline.options import ConfigCommand, derived_options
from pipeline.params import SECTIONS, ParamsError, section_model
from stages.options import option

#: Config keys a command declares by hand, and why: the CLI's own syntax or fallback, not a second declaration.
OWN_SYNTAX = {
    ("extract", "inputs"): "the bags are the command's argument",
    ("sequences", "splits"): "--splits train=rest,val=1 builds the whole splits section",
}


def _config_commands() -> list[ConfigCommand]:
    return [c for c in COMMANDS if isinstance(c, ConfigCommand)]


def test_every_stage_command_takes_its_options_from_its_config() -> None:
    names = {c.section for c in _config_commands()}
    assert names == set(SECTIONS), set(SECTIONS) - names


@pytest.mark.parametrize("command", _config_commands(), ids=lambda c: c.section)
def test_no_command_declares_a_config_key_by_hand(command: ConfigCommand) -> None:
    """The duplicates the issue named: an option declared in the command beside the config field it sets."""
    import inspect

    keys = set(section_model(command.section).model_fields)
    own = set(inspect.signature(command.command).parameters) - {"overrides", "common"}
    by_hand = {name for name in own & keys if (command.section, name) not in OWN_SYNTAX}
    assert not by_hand, f"croptrail {command.section} declares {sorted(by_hand)} by hand: use stages.options.option"


class _Toy(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    depth_trunc: float = option(3.0, "depth beyond this is ignored, m", gt=0)
    mode: Literal["fast", "exact"] = option("fast", "how hard to try")
    layers: list[int] = option([1, 2], "pyramid levels, coarse to fine")
    size: tuple[int, int] = option((64, 48), "network input", form="size")
    polish: bool = option(True, "refine by ICP", flag="--icp")
    hidden: int = 7  # a plain field: no option


def test_one_option_declaration_gives_flag_help_parsing_and_bounds() -> None:
    options = {o.key: o for o in derived_options(_Toy)}
    assert set(options) == {"depth_trunc", "mode", "layers", "size", "polish"}
    assert options["depth_trunc"].flag == "--depth-trunc" and options["depth_trunc"].kind is float
    assert options["polish"].flag == "--icp" and options["polish"].kind is bool
    assert options["mode"].typer_option.help == "How hard to try (fast | exact)."  # choices named, capitalised
    assert options["layers"].value("3, 4") == [3, 4]
    assert options["size"].value("128x96") == [128, 96] and options["size"].value("sb20") == "sb20"
    with pytest.raises(ParamsError, match="--layers 'a,b'"):
        options["layers"].value("a,b")
    with pytest.raises(ParamsError, match="--size '12x'"):
        options["size"].value("12x")
    with pytest.raises(ValidationError):  # the bound is the field's, checked by pydantic
        _Toy(depth_trunc=-1.0)


def test_a_new_config_field_is_a_working_flag_with_its_default_shown() -> None:
    """The docs' example (docs/architecture.md): one option(...) field, and the command has the flag."""
    import pipeline.options as options_module

    def toy(overrides: dict[str, Any]) -> None:
        typer.echo(repr(sorted(overrides.items())))

    command = ConfigCommand("toy", toy)
    original = options_module.section_model
    options_module.section_model = lambda section: _Toy if section == "toy" else original(section)  # type: ignore[assignment]
    try:
        toy_app = typer.Typer()
        toy_app.command()(command)

        @toy_app.callback()
        def _group() -> None:
            pass

        runner = CliRunner()
        result = runner.invoke(toy_app, ["toy", "--depth-trunc", "2.5", "--no-icp", "--layers", "1,2,3"])
        assert result.exit_code == 0, result.output
        assert "('depth_trunc', 2.5)" in result.output and "('polish', False)" in result.output
        assert "('layers', [1, 2, 3])" in result.output and "mode" not in result.output  # not given: not overridden
        bad = runner.invoke(toy_app, ["toy", "--layers", "x"])
        assert bad.exit_code == 2 and "--layers 'x'" in bad.output  # a user error, not a traceback
    finally:
        options_module.section_model = original  # type: ignore[assignment]


def test_a_nested_option_sets_one_field_and_keeps_the_sections_others(tmp_path: Any) -> None:
    """--no-kiss-icp sets refine.kiss_icp.enabled; the params file's other kiss_icp keys stay."""
    from pipeline.params import stage_config
    from stages.refine.config import RefineConfig

    params = tmp_path / "params.yaml"
    params.write_text("refine:\n  kiss_icp: {voxel_size: 0.05}\n")
    config = stage_config("refine", RefineConfig, params, {"kiss_icp.enabled": False})
    assert config.kiss_icp.enabled is False and config.kiss_icp.voxel_size == 0.05


def test_a_bad_flag_value_names_the_flag(tmp_path: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["train", "--loader-workers", "-3", "--raw", str(tmp_path / "none.zarr")])
    assert result.exit_code == 2
    assert "--loader-workers" in result.output


def test_the_options_reference_is_the_current_one() -> None:
    """docs/options.md's tables are generated from the same declarations as --help; a changed field fails here."""
    from pathlib import Path

    from pipeline.options import REFERENCE_MARKERS, reference_markdown

    text = (Path(__file__).resolve().parents[1] / "docs" / "options.md").read_text()
    start, end = REFERENCE_MARKERS
    shown = text[text.index(start) + len(start) : text.index(end)].strip()
    assert shown == reference_markdown().strip(), "docs/options.md is stale: python -m pipeline.options --update it"
    assert "| `--loader-workers` | `train.num_workers` | `1` |" in shown  # a renamed flag, with its config default
    assert "| `--kiss-icp/--no-kiss-icp` | `refine.kiss_icp.enabled` | `true` |" in shown  # a nested key


def test_the_shared_options_are_declared_once_and_reach_the_command(
    tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--json, --params (every stage command), --seeds with its fallback to params train.seeds, --workers: one
    declaration each (pipeline/options.py), handed to the command as ``common``."""
    import inspect

    for command in _config_commands():
        own = inspect.signature(command.command).parameters
        assert "params" not in own and ("as_json" not in own or command.section == "extract"), command.section
        shown = inspect.signature(command).parameters
        assert "params" in shown and "as_json" in shown, command.section
    monkeypatch.chdir(tmp_path)
    (tmp_path / "params.yaml").write_text("train:\n  seeds: [3, 4]\n")
    seen: dict[str, Any] = {}

    def fake(overrides: dict[str, Any], common: Any) -> None:
        seen["common"] = common

    command = ConfigCommand("robustness", fake, ("as_json", "params", "seeds"))
    command(params=None, as_json=True, seeds=None)
    assert seen["common"].seeds == [3, 4] and seen["common"].as_json is True  # the DVC matrix's seeds
    command(params=None, as_json=False, seeds="7")
    assert seen["common"].seeds == [7]


def test_facts_about_a_field_are_declared_on_it_and_read_back() -> None:
    """Store inputs, default-layout paths and resume-critical keys come from the fields' own declarations."""
    from pydantic import BaseModel, Field

    from stages.options import facts, layout_rules, option, resume_keys, store_keys
    from stages.runtime import layout_path

    class Toy(BaseModel):
        raw: str = option("data/raw.zarr", "input", store="read", layout="raw")
        out: str = option("data/x.zarr", "output", store="write", layout="registration")
        report: str = option("reports/x", "report folder", layout="reports/x")
        video: str | None = option(None, "a local file")
        width: float = Field(1.0, json_schema_extra=facts(resume=True))

    assert store_keys(Toy) == ("raw", "out")
    assert layout_rules(Toy) == {"raw": "raw", "out": "registration", "report": "reports/x"}
    assert resume_keys(Toy) == ("width",)
    assert [layout_path(r, "field") for r in layout_rules(Toy).values()] == [
        "data/field/raw.zarr",
        "data/field/registration.zarr",
        "reports/x/field",
    ]


def test_the_stages_declare_their_stores_and_resume_keys() -> None:
    from pipeline.params import section_model
    from stages.options import resume_keys, store_keys

    assert store_keys(section_model("register")) == ("raw", "poses", "sequences", "out")
    assert "video" not in store_keys(section_model("predict")) and "out" in store_keys(section_model("predict"))
    keys = resume_keys(section_model("train"))
    assert {"model", "size", "width", "output_stride"} <= set(keys) and "lr" not in keys
