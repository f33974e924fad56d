"""params.yaml -> typed stage configs: defaults <- file section <- command-line flags, with clear errors."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import pytest
from pydantic import BaseModel, ConfigDict, model_validator

from pipeline import params
from pipeline.params import ParamsError, read_params, section_model, stage_config


class Toy(BaseModel):
    """A small stage config, registered as section ``toy`` for these tests."""

    model_config = ConfigDict(extra="forbid")

    count: int = 3
    name: str = "plain"
    rate: float = 1.5

    @model_validator(mode="after")
    def _check(self) -> Toy:
        if self.name == "forbidden":
            raise ValueError("name may not be 'forbidden'")
        return self


@pytest.fixture
def sections(monkeypatch, tmp_path):
    """Register the toy section (and simulate) and run in an empty folder, so ./params.yaml is ours."""
    monkeypatch.setitem(params.SECTIONS, "toy", f"{__name__}:Toy")
    monkeypatch.setitem(params.SECTIONS, "simulate", "stages.simulate.config:SimulateConfig")
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture
def SimulateConfig():  # noqa: N802 - the class itself
    """The real simulate config, imported per test so that the rest of this file runs while that stage is in flux."""
    from stages.simulate.config import SimulateConfig

    return SimulateConfig


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_defaults_when_params_yaml_is_absent(sections):
    assert not Path("params.yaml").exists()
    config = stage_config("toy", Toy)
    assert config == Toy()
    assert (config.count, config.name, config.rate) == (3, "plain", 1.5)


def test_empty_file_and_empty_section_give_defaults(sections):
    write(sections / "params.yaml", "")
    assert stage_config("toy", Toy) == Toy()
    write(sections / "params.yaml", "toy:\n")
    assert stage_config("toy", Toy) == Toy()


def test_section_values_override_defaults(sections):
    write(sections / "params.yaml", "toy:\n  count: 7\n  name: file\n")
    config = stage_config("toy", Toy)
    assert (config.count, config.name, config.rate) == (7, "file", 1.5)


def test_other_sections_are_ignored(sections):
    write(sections / "params.yaml", "simulate:\n  fps: 10.0\ntoy:\n  count: 2\n")
    assert stage_config("toy", Toy).count == 2


def test_explicit_params_path(sections, tmp_path):
    other = write(tmp_path / "custom.yaml", "toy:\n  rate: 0.25\n")
    write(sections / "params.yaml", "toy:\n  rate: 9.0\n")
    assert stage_config("toy", Toy, other).rate == 0.25


def test_cli_overrides_beat_the_file_and_none_means_not_given(sections):
    write(sections / "params.yaml", "toy:\n  count: 7\n  name: file\n")
    config = stage_config("toy", Toy, overrides={"count": 11, "name": None, "rate": None})
    assert (config.count, config.name, config.rate) == (11, "file", 1.5)
    assert stage_config("toy", Toy, overrides={"rate": 0.0}).rate == 0.0  # falsy but given


def test_unknown_key_names_the_key_and_the_file(sections):
    path = write(sections / "params.yaml", "toy:\n  count: 2\n  colour: red\n")
    with pytest.raises(ParamsError) as info:
        stage_config("toy", Toy)
    message = str(info.value)
    assert "unknown key 'toy.colour'" in message
    assert f"in {path.name}" in message or str(path) in message
    assert "count" not in message


def test_wrong_type_names_the_key_and_the_file(sections):
    write(sections / "params.yaml", "toy:\n  count: many\n")
    with pytest.raises(ParamsError) as info:
        stage_config("toy", Toy)
    message = str(info.value)
    assert "'toy.count' in params.yaml" in message
    assert "'many'" in message
    assert "valid integer" in message


def test_wrong_type_from_the_command_line_names_the_flag_typed(sections):
    write(sections / "params.yaml", "toy:\n  count: 2\n")
    with pytest.raises(ParamsError, match=r"--count: Input should be a valid integer.*\(got lots\)") as info:
        stage_config("toy", Toy, overrides={"count": "lots"})
    assert "toy.count" not in str(info.value) and "command line" not in str(info.value)
    with pytest.raises(ParamsError, match=r"--how-many: Input should be a valid integer"):
        stage_config("toy", Toy, overrides={"count": "lots"}, flags={"count": "--how-many"})


def test_model_level_error_is_explained_not_a_crash(sections):
    write(sections / "params.yaml", "toy:\n  name: forbidden\n")
    with pytest.raises(ParamsError, match=r"toy parameters \(from params.yaml\): name may not be 'forbidden'"):
        stage_config("toy", Toy)


def test_unknown_section_is_an_error(sections):
    write(sections / "params.yaml", "toy: {}\nregistr:\n  sources: [wheel]\n")
    with pytest.raises(ParamsError) as info:
        stage_config("toy", Toy)
    message = str(info.value)
    assert "params.yaml: unknown section(s) registr" in message
    assert "known sections are" in message and "toy" in message


def test_explicit_params_path_missing(sections, tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ParamsError, match=r"params file .*nope.yaml does not exist; pass an existing file to --params"):
        stage_config("toy", Toy, missing)


@pytest.mark.parametrize(
    ("text", "kind"), [("- toy\n- simulate\n", "list"), ("just a string\n", "str"), ("42\n", "int")]
)
def test_non_mapping_yaml_is_an_error(sections, text, kind):
    write(sections / "params.yaml", text)
    with pytest.raises(ParamsError, match=rf"params.yaml must be a mapping of stage sections .*not {kind}"):
        read_params(None)


def test_non_mapping_section_is_an_error(sections):
    write(sections / "params.yaml", "toy: 5\n")
    with pytest.raises(ParamsError, match=r"params.yaml: section 'toy' must be a mapping of keys, not int"):
        stage_config("toy", Toy)


def test_invalid_yaml_is_an_error(sections):
    write(sections / "params.yaml", "toy: [unclosed\n")
    with pytest.raises(ParamsError, match=r"params.yaml is not valid YAML"):
        stage_config("toy", Toy)


def test_section_model_resolves_lazily(sections, SimulateConfig):
    assert section_model("toy") is Toy
    assert section_model("simulate") is SimulateConfig


# -------------------------------------------------------------------------- the real simulate config


def test_simulate_defaults_and_nested_values(sections, SimulateConfig):
    write(sections / "params.yaml", "simulate:\n  fps: 30\n  colour:\n    jpeg: true\n")
    config = stage_config("simulate", SimulateConfig)
    assert config.fps == 30.0
    assert config.colour.jpeg is True
    assert config.colour.jpeg_quality == 90  # nested defaults survive a partial nested section
    assert config.width == SimulateConfig().width


def test_simulate_wrong_type(sections, SimulateConfig):
    write(sections / "params.yaml", "simulate:\n  fps: fast\n")
    with pytest.raises(ParamsError) as info:
        stage_config("simulate", SimulateConfig)
    message = str(info.value)
    assert "'simulate.fps' in params.yaml" in message
    assert "'fast'" in message


def test_simulate_nested_unknown_key(sections, SimulateConfig):
    write(sections / "params.yaml", "simulate:\n  colour:\n    foo: 1\n")
    with pytest.raises(ParamsError, match=r"unknown key 'simulate.colour.foo' in params.yaml"):
        stage_config("simulate", SimulateConfig)


def test_simulate_cross_field_check_is_explained(sections, SimulateConfig):
    write(sections / "params.yaml", "simulate:\n  fps: 500\n")
    with pytest.raises(
        ParamsError, match=r"simulate parameters \(from params.yaml\): .*fps must be in \(0, 120\], got 500"
    ):
        stage_config("simulate", SimulateConfig)
    write(sections / "params.yaml", "simulate:\n  fps: 30\n")
    with pytest.raises(
        ParamsError, match=r"simulate parameters \(from params.yaml, --width 100\): width 100 is not supported"
    ) as info:
        stage_config("simulate", SimulateConfig, overrides={"width": 100})
    assert "Value error" not in str(info.value)


# -------------------------------------------------------------------------- errors that name what was typed


class Nested(BaseModel):
    model_config = ConfigDict(extra="forbid")

    color: str | None = None
    depth: str | None = None


class Choosy(BaseModel):
    model_config = ConfigDict(extra="forbid")

    stamps: Literal["header", "receive"] = "header"
    depth_scale: float | None = None
    topics: Nested = Nested()


@pytest.fixture
def choosy(monkeypatch, sections):
    monkeypatch.setitem(params.SECTIONS, "choosy", f"{__name__}:Choosy")
    return sections


def test_a_bad_choice_on_the_command_line_names_the_flag_and_the_choices(choosy):
    with pytest.raises(ParamsError) as info:
        stage_config("choosy", Choosy, overrides={"stamps": "foo"})
    message = str(info.value)
    assert "--stamps: 'foo' is not one of header, receive" in message
    assert "choosy.stamps" not in message and "command line" not in message


def test_a_bad_choice_in_the_file_names_the_key_and_the_file(choosy):
    write(choosy / "params.yaml", "choosy:\n  stamps: foo\n")
    with pytest.raises(ParamsError, match=r"'choosy.stamps' in params.yaml: 'foo' is not one of header, receive"):
        stage_config("choosy", Choosy)


def test_a_params_key_typo_gets_did_you_mean_also_nested(choosy):
    write(choosy / "params.yaml", "choosy:\n  depth_scal: 2\n  topics:\n    colour: /rgb\n")
    with pytest.raises(ParamsError) as info:
        stage_config("choosy", Choosy)
    message = str(info.value)
    assert "unknown key 'choosy.depth_scal' in params.yaml (did you mean 'choosy.depth_scale'?)" in message
    assert "unknown key 'choosy.topics.colour' in params.yaml (did you mean 'choosy.topics.color'?)" in message


def test_an_unrelated_unknown_key_gets_no_guess(choosy):
    write(choosy / "params.yaml", "choosy:\n  zzzz: 2\n")
    with pytest.raises(ParamsError) as info:
        stage_config("choosy", Choosy)
    assert "unknown key 'choosy.zzzz'" in str(info.value) and "did you mean" not in str(info.value)


def test_a_section_typo_gets_did_you_mean(choosy):
    write(choosy / "params.yaml", "choosyy: {}\n")
    with pytest.raises(ParamsError, match=r"unknown section\(s\) choosyy \(did you mean section 'choosy'\?\)"):
        stage_config("choosy", Choosy)


def test_the_real_extract_topics_colour_key_suggests_color(sections):
    from stages.extract.config import ExtractConfig

    path = write(sections / "params.yaml", "extract:\n  topics:\n    colour: /camera/rgb\n")
    with pytest.raises(ParamsError, match=r"did you mean 'extract.topics.color'\?"):
        stage_config("extract", ExtractConfig, path)


def test_no_pydantic_prefix_in_any_message():
    from data_schema.errors import pydantic_message

    assert pydantic_message({"msg": "Value error, width 100 is bad", "type": "value_error"}) == "width 100 is bad"
    assert pydantic_message({"msg": "Assertion failed, x", "type": "assertion_error"}) == "x"
    literal = {
        "msg": "Input should be 'a', 'b' or 'c'",
        "type": "literal_error",
        "input": "d",
        "ctx": {"expected": "'a', 'b' or 'c'"},
    }
    assert pydantic_message(literal) == "'d' is not one of a, b, c"


# ------------------------------------------------------------------ later stages name only what the matrix trains

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("profile", ["params.yaml", "params-bench.yaml", "params-paper.yaml"])
def test_the_shipped_profiles_train_what_their_later_stages_name(profile: str) -> None:
    read_params(REPO / profile)  # raises when robustness or predict names an untrained model


@pytest.mark.parametrize(
    ("text", "named"),
    [
        # robustness' baseline dropped from the matrix: found before the first stage, not after the matrix trained
        (
            "evaluate: {experiments: [unet-random, st-atte-random-refined]}\n"
            "robustness: {experiments: [st-atte-random-refined], baselines: [t-atte-random]}\n",
            "robustness.baselines names 't-atte-random'",
        ),
        (
            "evaluate: {experiments: [unet-random]}\nrobustness: {baselines: [unet-random]}\n",
            "robustness.experiments names 'st-atte-random-refined'",  # the section's default, not in the matrix
        ),
        (
            "evaluate: {experiments: [unet-random]}\npredict: {experiment: st-gru-random-refined}\n",
            "predict.experiment 'st-gru-random-refined' with predict.seed 0",
        ),
        (
            "train: {seeds: [0, 1]}\nevaluate: {experiments: [unet-random], ablations: [t-gru-random], "
            "ablation_seeds: [0]}\nrobustness: {experiments: [], baselines: [t-gru-random]}\n",
            "'t-gru-random' (seeds [1]: train.seeds)",  # an ablation trained with fewer seeds than robustness scores
        ),
    ],
)
def test_a_params_file_naming_untrained_models_is_refused_naming_the_keys(
    tmp_path: Path, text: str, named: str
) -> None:
    with pytest.raises(ParamsError, match="which the experiment matrix does not train") as caught:
        read_params(write(tmp_path / "params.yaml", text))
    assert named in str(caught.value)


def test_a_file_without_robustness_or_predict_sections_is_not_checked(tmp_path: Path) -> None:
    data, _ = read_params(write(tmp_path / "params.yaml", "evaluate: {experiments: [unet-random]}\n"))
    assert data["evaluate"]["experiments"] == ["unet-random"]


def test_an_inconsistent_params_file_stops_the_first_stage_and_writes_nothing(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from pipeline.cli import app

    params_file = write(
        tmp_path / "params.yaml",
        "evaluate: {experiments: [unet-random]}\npredict: {experiment: st-atte-random-refined, seed: 0}\n",
    )
    out = tmp_path / "bags"
    result = CliRunner().invoke(app, ["simulate", "--params", str(params_file), "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert "predict.experiment 'st-atte-random-refined'" in result.output and not out.exists()


def test_committed_docs_hold_no_absolute_path_of_the_machine_that_made_them() -> None:
    import re

    machine_path = re.compile(r"(?<![\w.~-])/(work|tmp|root|home|Users|mnt|opt|var/folders|private)/[\w.-]")
    found = [
        f"{path.relative_to(REPO)}:{number}"
        for path in sorted((REPO / "docs").rglob("*"))
        if path.suffix in {".md", ".json", ".yaml", ".txt", ".csv"}
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1)
        if machine_path.search(line)
    ]
    assert not found, f"absolute machine paths in docs/: {found[:10]}"


def test_provenance_paths_inside_the_project_are_relative(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from data_schema.storage.location import portable

    monkeypatch.chdir(tmp_path)
    assert portable(str(tmp_path / "data" / "raw.zarr")) == "data/raw.zarr"
    assert portable("data/raw.zarr") == "data/raw.zarr"
    assert portable("s3://bucket/raw.zarr") == "s3://bucket/raw.zarr"
    assert portable(f"file://{tmp_path}/raw.zarr") == "raw.zarr"
    assert portable("/elsewhere/raw.zarr") == "/elsewhere/raw.zarr"  # outside the project: as given
