"""One default layout (data/<preset>/...), and problems caught at the stage that causes them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from data_schema import open_store
from pipeline.cli import app
from pipeline.params import stage_config
from stages.extract import ExtractConfig
from stages.refine import RefineConfig
from stages.register import RegisterConfig
from stages.runtime import input_stores
from stages.sequences import SequencesConfig


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def copy_bags(simulated_bag, dest: Path, names=("field_0000_000.bag",), manifest=True, preset=None) -> Path:
    dest.mkdir(parents=True)
    for name in names:
        shutil.copy(simulated_bag("ros1"), dest / name)
    if manifest:
        data = json.loads((simulated_bag("ros1").parent / "simulation.json").read_text())
        if preset:
            data["config"]["preset"] = preset
        (dest / "simulation.json").write_text(json.dumps(data))
    return dest


def test_extract_without_input_names_the_expected_input_and_writes_nothing(in_tmp):
    result = CliRunner().invoke(app, ["extract", "--out", "raw.zarr"])
    assert result.exit_code == 2
    assert "no bags given" in result.stderr and "--preset field to read data/bags/field/" in result.stderr
    assert list(in_tmp.iterdir()) == []


@pytest.mark.slow
def test_default_extract_then_the_default_stores_of_every_later_stage(in_tmp, simulated_bag):
    """extract --preset field reads data/bags/field and writes the store train --preset field reads by default."""
    copy_bags(simulated_bag, in_tmp / "data/bags/field")
    result = CliRunner().invoke(app, ["extract", "--preset", "field", "--workers", "1"])
    assert result.exit_code == 0, result.output
    raw = "data/field/raw.zarr"
    assert open_store(raw, "raw") and input_stores("field").raw == raw
    assert stage_config("refine", RefineConfig, preset="field").raw == raw
    assert stage_config("sequences", SequencesConfig, preset="field").raw == raw
    register = stage_config("register", RegisterConfig, preset="field")
    assert (register.raw, register.poses) == (raw, "data/field/poses.zarr")
    assert register.sequences == input_stores("field").sequences
    # the bags' own preset picks the output too, without --preset
    shutil.rmtree(raw)
    assert CliRunner().invoke(app, ["extract", "data/bags/field", "--workers", "1"]).exit_code == 0
    assert Path(raw).exists()
    # a default sequences reads it (one recording: the params leave val and eval empty on purpose)
    Path("params.yaml").write_text("sequences:\n  splits: {counts: {train: rest, val: 0, eval: 0}}\n")
    seq = CliRunner().invoke(app, ["sequences"])
    assert seq.exit_code == 0, seq.output
    assert open_store("data/field/sequences.zarr", "sequences")


def test_bags_of_two_presets_are_refused_naming_bags_and_classes(in_tmp, simulated_bag):
    field = copy_bags(simulated_bag, in_tmp / "field")
    glass = copy_bags(simulated_bag, in_tmp / "glass", names=("glasshouse_0000_000.bag",), preset="glasshouse")
    result = CliRunner().invoke(app, ["extract", str(field), str(glass), "--out", "raw.zarr", "--workers", "1"])
    assert result.exit_code == 2
    text = " ".join(result.stderr.split())
    assert "glasshouse_0000_000.bag: preset glasshouse, class names ['background', 'fruit']" in text
    assert "field_0000_000.bag: preset field, class names ['background', 'crop', 'weed']" in text
    assert not Path("raw.zarr").exists()
    wrong = CliRunner().invoke(app, ["extract", str(glass), "--preset", "field", "--workers", "1"])
    assert wrong.exit_code == 2 and "simulated with preset glasshouse" in wrong.stderr


@pytest.mark.slow
def test_labels_without_class_names_warn_and_replacing_a_store_names_what_is_lost(in_tmp, simulated_bag):
    plain = copy_bags(simulated_bag, in_tmp / "plain", names=("a.bag", "b.bag"), manifest=False)
    result = CliRunner().invoke(app, ["extract", str(plain), "--out", "raw.zarr", "--workers", "2"])
    assert result.exit_code == 0, result.output
    assert "a: 2 labelled frame(s) but no class names" in " ".join(result.stdout.split())
    stored = open_store("raw.zarr", "raw").group("a").attrs["summary"]["warnings"]
    assert any("no class names" in w for w in stored)
    (plain / "b.bag").unlink()
    again = CliRunner().invoke(app, ["extract", str(plain), "--out", "raw.zarr", "--workers", "1", "--json"])
    assert again.exit_code == 0, again.output
    replaced = json.loads(again.stdout)["replaced"]
    assert replaced == {"path": "raw.zarr", "recordings": ["a", "b"], "dropped": ["b"]}
    assert ExtractConfig().inputs == []


#: Tiny parameters for the whole default chain (3 recordings of 1 s at 128x96: one per split; a 2-step training).
TINY_CHAIN = """
simulate: {recordings: 3, duration: 1.0, width: 128, height: 96, label_every: 5}
refine: {kiss_icp: {enabled: false}}
sequences: {splits: {counts: {train: 1, val: 1, eval: 1}}}
register: {sources: [refined]}
train: {size: [64, 48], width: 0.0625, steps: 2, val_every_steps: 2, decay_steps: 2, batch_size: 2, threads: 1}
"""


@pytest.mark.slow
def test_a_default_extract_then_a_default_train_preset_field(in_tmp):
    """The issue's target: simulate, extract --preset field, then refine, sequences, register and train --preset field
    with their defaults (tiny params) find each other's stores; the trained folder is where evaluate looks."""
    Path("params.yaml").write_text(TINY_CHAIN)
    for step in (
        ["simulate", "--preset", "field"],
        ["extract", "--preset", "field"],
        ["refine"],
        ["sequences"],
        ["register"],
        ["train", "--preset", "field", "--no-progress", "--json"],
    ):
        inline = ["--workers", "1"] if step[0] not in ("sequences", "train") else []
        result = CliRunner().invoke(app, [*step, *inline])
        assert result.exit_code == 0, (step, result.output)
    assert sorted(p.name for p in Path("data/field").iterdir()) == [
        "poses.zarr",
        "raw.zarr",
        "registration.zarr",
        "sequences.zarr",
    ]
    trained = json.loads(result.stdout)
    assert trained["out"] == "checkpoints/field/st-atte-random-refined/seed0"
    assert (Path(trained["out"]) / "model.json").exists() and trained["steps"] == 2
