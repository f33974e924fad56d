"""The nuisance study as a DVC pipeline of the ordinary stages, end to end at a tiny size, and the
refusals of its scoring stage (`croptrail nuisances`): foreign trained folders, data sets that do not pair, missing
data sets."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml
from dvc_helpers import BIN, init_repo, run_in

from stages.nuisances import NuisancesConfig, NuisancesError
from stages.nuisances import run as score

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "nuisances"
TINY = {
    "simulate": {"recordings": 3, "duration": 1.2, "width": 96, "height": 64, "label_every": 2},
    "sequences": {
        "spacings": {"random": {"delta_max": 2, "variants": 1}},
        "splits": {"by": "recording", "counts": {"train": 1, "val": 1, "eval": 1}},
    },
    "train": {
        "size": [64, 48],
        "steps": 2,
        "val_every_steps": 1,
        "decay_steps": 1,
        "batch_size": 2,
        "num_workers": 0,
        "cache": False,
    },
    "nuisances": {
        "datasets": ["clean", "glare"],
        "experiments": ["t-atte-random", "st-atte-random-refined"],
        "seeds": [0],
        "bootstrap": 100,
    },
}


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A scratch git + DVC repository holding the study's dvc.yaml and a shrunken copy of its params, reproduced."""
    if shutil.which("git") is None:
        pytest.skip("git is needed for a DVC repository")
    repo = tmp_path_factory.mktemp("study") / "project"
    folder = repo / "studies" / "nuisances"
    folder.mkdir(parents=True)
    shutil.copy(STUDY / "dvc.yaml", folder / "dvc.yaml")
    params = yaml.safe_load((STUDY / "params.yaml").read_text())
    for section, values in TINY.items():
        params[section] = {**params.get(section, {}), **values}
    (folder / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    (repo / ".gitignore").write_text("data/\nreports/\ncheckpoints/\n")
    init_repo(repo)
    first = run_in([str(BIN / "dvc"), "repro", "studies/nuisances/dvc.yaml"], repo)
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-4000:]
    return folder


@pytest.mark.slow
def test_the_study_runs_as_dvc_stages_and_a_second_repro_does_nothing(study: Path) -> None:
    repo = study.parents[1]
    again = run_in([str(BIN / "dvc"), "repro", "studies/nuisances/dvc.yaml"], repo)
    assert again.returncode == 0 and "Running stage" not in again.stdout, again.stdout[-2000:]
    for stage in ("simulate@field-glare", "refine@field-clean", "train@field-glare-st-atte-random-refined-0"):
        assert stage in (study / "dvc.lock").read_text()
    report = json.loads((study / "reports/field/nuisances.json").read_text())
    assert report["provenance"]["commit"] and report["provenance"]["data_sets"]["glare"]["raw"].endswith("raw.zarr")
    (glare,) = report["nuisances"]
    assert glare["variant"] == "glare" and 0 < glare["affected_share"] < 1
    arms = {(s["arm"], s["experiment"], s["region"]) for s in glare["scores"]}
    for arm in ("clean→glare", "glare→glare"):
        for experiment in TINY["nuisances"]["experiments"]:
            for region in ("all", "affected", "unaffected"):
                assert (arm, experiment, region) in arms
    labels = {d["difference"] for d in glare["differences"]}
    assert "st-atte-random-refined − t-atte-random" in labels
    assert "t-atte-random: trained on glare − trained clean" in labels
    assert [d["difference"] for d in report["clean_differences"]] == ["st-atte-random-refined − t-atte-random"]
    assert report["undecidable"]  # one seed, one eval recording: nothing is marked
    text = (study / "reports/field/nuisances.md").read_text()
    assert "Nothing is marked" in text and "## glare" in text and "**" not in text.split("## Clean")[1]
    assert (study / "reports/field/nuisances.png").stat().st_size > 10_000


def _copy(study: Path, tmp_path: Path) -> tuple[Path, Path]:
    data, checkpoints = tmp_path / "data", tmp_path / "checkpoints"
    for name in ("field-clean", "field-glare"):
        shutil.copytree(study / "data" / name, data / name)
    shutil.copytree(study / "checkpoints", checkpoints)
    return data, checkpoints


def _config(data: Path, checkpoints: Path, out: Path) -> NuisancesConfig:
    values = {k: v for k, v in TINY["nuisances"].items()}
    return NuisancesConfig(data=str(data), checkpoints=str(checkpoints), out=str(out), **values)


def test_a_folder_trained_on_other_data_than_its_arm_declares_is_refused_naming_both(
    study: Path, tmp_path: Path
) -> None:
    data, checkpoints = _copy(study, tmp_path)
    clean_arm = checkpoints / "field-clean" / "t-atte-random" / "seed0"
    shutil.rmtree(clean_arm)
    shutil.copytree(checkpoints / "field-glare" / "t-atte-random" / "seed0", clean_arm)
    out = tmp_path / "out"
    with pytest.raises(NuisancesError) as caught:
        score(_config(data, checkpoints, out))
    message = str(caught.value)
    assert str(clean_arm) in message and str(data / "field-clean" / "raw.zarr") in message
    assert not out.exists()


def test_data_sets_whose_eval_images_differ_are_refused(study: Path, tmp_path: Path) -> None:
    from stages.sequences import SequencesConfig
    from stages.sequences import run as sequences

    data, checkpoints = _copy(study, tmp_path)
    glare = data / "field-glare"
    shutil.rmtree(glare / "sequences.zarr")
    params = yaml.safe_load((study / "params.yaml").read_text())["sequences"]
    params["splits"]["counts"] = {"train": 1, "val": 0, "eval": 2}
    sequences(
        SequencesConfig.model_validate({**params, "raw": str(glare / "raw.zarr"), "out": str(glare / "sequences.zarr")})
    )
    out = tmp_path / "out"
    with pytest.raises(NuisancesError, match="same seed") as caught:
        score(_config(data, checkpoints, out))
    assert str(glare / "sequences.zarr") in str(caught.value) and not out.exists()


def test_a_missing_data_set_names_what_to_build(study: Path, tmp_path: Path) -> None:
    data, checkpoints = _copy(study, tmp_path)
    shutil.rmtree(data / "field-glare" / "registration.zarr")
    with pytest.raises(NuisancesError, match="registration.zarr missing") as caught:
        score(_config(data, checkpoints, tmp_path / "out"))
    assert "dvc repro studies/nuisances/dvc.yaml" in str(caught.value)


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"datasets": ["glare"]}, "lacks 'clean'"),
        ({"datasets": ["clean", "rain"]}, "not data sets of the study"),
        ({"datasets": ["clean", "glare", "glare"]}, "twice"),
        ({"seeds": []}, "empty"),
        ({"experiments": ["st-atte"]}, "no spacing mode"),
    ],
)
def test_bad_study_parameters_are_refused_at_load(values: dict, message: str) -> None:
    from pydantic import ValidationError

    with pytest.raises((ValidationError, ValueError), match=message):
        NuisancesConfig.model_validate(values)
