"""croptrail evaluate on tiny trained models: metrics against a hand-computed confusion matrix, the tables with
seeds and paired bootstrap intervals, the figures, the DVC metrics file, the guards and bad inputs."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
import scipy.stats
import torch
import yaml
from torch.utils.data import DataLoader
from train_helpers import build_stores, tiny_config
from typer.testing import CliRunner

from models.trained import forward, load_trained
from pipeline.cli import app
from pipeline.params import stage_config
from stages.evaluate import EvaluateConfig, EvaluateError, run
from stages.train import run as train
from stages.train.data import check_inputs, make_dataset

#: Enough folders for a row of every table: Table I (UNet, T-Atte, ST-Atte), II (T-/ST-Atte), III (ST-Atte).
EXPERIMENTS = [
    "unet-random",
    "t-atte-random",
    "st-atte-random-refined",
    "t-atte-regular",
    "st-atte-regular-refined",
    "st-atte-random-wheel",
]
#: Trained with a second seed too (seeds [0, 1]).
SEEDED = ["unet-random", "t-atte-random", "st-atte-random-refined"]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("evaluate")
    stores = build_stores(base / "stores")
    for name in EXPERIMENTS:
        for seed in (0, 1) if name in SEEDED else (0,):
            train(
                tiny_config(
                    stores, base / "checkpoints" / name / f"seed{seed}", name, epochs=1, max_train_batches=1, seed=seed
                )
            )
    return {**stores, "checkpoints": base / "checkpoints", "base": base}


def config(setup: dict[str, Path], **kwargs: object) -> EvaluateConfig:
    values = {
        "experiments": EXPERIMENTS,
        "raw": str(setup["raw"]),
        "sequences": str(setup["sequences"]),
        "registration": str(setup["registration"]),
        "checkpoints": str(setup["checkpoints"]),
        "out": str(setup["base"] / "report"),
        "metrics": str(setup["base"] / "metrics" / "field.json"),
        "panels": 2,
        "device": "cpu",
    }
    values.update(kwargs)
    return EvaluateConfig.model_validate(values)


@pytest.fixture(scope="module")
def evaluated(setup: dict[str, Path]):
    return run(config(setup))


@pytest.fixture(scope="module")
def seeded(setup: dict[str, Path]):
    return run(
        config(
            setup,
            experiments=SEEDED,
            seeds=[0, 1],
            out=str(setup["base"] / "report2"),
            metrics=str(setup["base"] / "metrics" / "seeded.json"),
        )
    )


def hand_confusion(setup: dict[str, Path], name: str, spacing: str, seed: int = 0) -> np.ndarray:
    """The eval split's confusion matrix M[gt, pred], counted with numpy from the model's own predictions."""
    network, meta = load_trained(setup["checkpoints"] / name / f"seed{seed}")
    train_config = tiny_config(setup, setup["base"] / "unused", meta["experiment"])
    dataset = make_dataset(check_inputs(train_config), train_config, "eval", spacing=spacing)
    k = len(meta["classes"])
    matrix = np.zeros((k, k), np.int64)
    with torch.inference_mode():
        for batch in DataLoader(dataset, batch_size=2):
            pred = forward(
                network, meta["model"], batch["frames"], batch.get("shift"), batch.get("target_depth")
            ).argmax(1)
            gt, pr = batch["label"].numpy().ravel(), pred.numpy().ravel()
            keep = gt != 255
            np.add.at(matrix, (gt[keep], pr[keep]), 1)
    return matrix


@pytest.mark.slow
def test_metrics_match_a_hand_computed_confusion_matrix(setup, evaluated) -> None:
    results = json.loads((setup["base"] / "report" / "results.json").read_text())
    per_image = np.load(setup["base"] / "report" / "per_image.npz")
    for key, ev in results["evaluations"].items():
        name, spacing = key.split("@")
        name, seed = name.split("/seed")
        matrix = hand_confusion(setup, name, spacing, int(seed))
        arrays = results["per_image_counts"]["arrays"][key]
        assert np.array_equal(per_image[arrays["matrices"]].sum(0), matrix), key  # per-sample counts add up
        assert np.array_equal(np.array(ev["confusion_matrix"]), matrix), key
        tp = np.diag(matrix).astype(float)
        union = matrix.sum(0) + matrix.sum(1) - tp
        iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
        w = np.array(ev["class_weights"])
        defined = ~np.isnan(iou)
        for c, value in zip(ev["classes"], iou, strict=True):
            assert ev["iou"][c] == (None if math.isnan(value) else pytest.approx(100 * value, abs=0.006))
        assert ev["miou"] == pytest.approx(100 * np.nanmean(iou), abs=0.006)
        assert ev["wiou"] == pytest.approx(100 * (w * np.nan_to_num(iou))[defined].sum() / w[defined].sum(), abs=0.006)
        assert ev["samples"] == len(ev["per_image"]) == (6 if spacing == "random" else 3)


def test_tables_cells_and_metrics_file(setup, evaluated) -> None:
    tables = evaluated.tables
    assert list(tables.table1) == ["unet", "t-atte", "st-atte"]
    assert list(tables.table2) == ["t-atte", "st-atte"] and list(tables.table3) == ["st-atte"]
    reg, rnd = tables.table2["st-atte"]
    assert (reg.train_spacing, reg.test_spacing, rnd.train_spacing, rnd.test_spacing) == ("regular",) * 3 + ("random",)
    wheel, refined = tables.table3["st-atte"]
    assert (wheel.odometry, refined.odometry) == ("wheel", "refined")
    assert refined is tables.table1["st-atte"]
    metrics = json.loads((setup["base"] / "metrics" / "field.json").read_text())
    assert metrics["metric"] == "wiou"  # field preset -> wIoU (paper)
    assert metrics["table1"]["unet"]["delta_bl"]["mean"] == 0.0
    assert metrics["table1"]["unet"]["delta_bl"]["lo"] == metrics["table1"]["unet"]["delta_bl"]["hi"] == 0.0
    assert metrics["table1"]["st-atte"]["mean"] == pytest.approx(100 * refined.wiou, abs=0.006)
    cell = metrics["table1"]["st-atte"]
    # one seed, one eval recording, 3 images: neither level can be resampled, so there is no interval and
    # nothing can be decided (the tables say so instead of printing an interval blind to both)
    assert cell["seeds"] == 1 and cell["sd_seeds"] is None and cell["lo"] is None and not cell["decidable"]
    assert "1 seed" in cell["not_decidable_because"] and "1 eval recording" in cell["not_decidable_because"]
    assert not metrics["decidable"] and metrics["recordings"] == 1
    assert metrics["missing"]["table1"] == {
        "deeplabv3": ["deeplabv3-random"],
        "t-gru": ["t-gru-random"],
        "st-gru": ["st-gru-random-refined"],
    }
    assert metrics["table2"]["st-atte"]["delta"]["mean"] == pytest.approx(100 * (rnd.wiou - reg.wiou), abs=0.02)
    assert set(metrics["table3"]["st-atte"]) == {"wheel", "refined", "delta"}
    assert set(metrics["st_minus_t"]) == {"st-atte@random/random", "st-atte@regular/regular", "st-atte@regular/random"}
    text = (setup["base"] / "report" / "tables.md").read_text()
    for heading in ("## Table I", "## Table II", "## Table III", "## ST minus T", "## Per-class IoU"):
        assert heading in text
    assert "| ST-Atte |" in text and "paper SB20" in text and "lacks deeplabv3" in text and "IN-SAMPLE" not in text
    assert "interval over seeds and eval blocks" in text and "No claim can be decided" in text
    assert not [line for line in text.splitlines() if line.startswith("| ") and "**" in line]  # no cell is marked
    assert "| DeepLabV3 | not trained: deeplabv3-random |" in text  # a missing row stays, naming its training
    claims_md = (setup["base"] / "report" / "claims.md").read_text()
    claims_json = json.loads((setup["base"] / "report" / "claims.json").read_text())
    assert len(claims_json["effects"]) == 13 and "No claim can be decided" in claims_md
    verdicts = {e["effect"]: e["verdict"] for e in claims_json["effects"]}
    assert verdicts["T-Atte − UNet"] == "inconclusive" and verdicts["T-GRU − UNet"] == "missing"
    assert "missing: t-gru-random" in claims_md and "train deeplabv3-random" in claims_md
    assert claims_json["provenance"]["profile"] is None and "not a registered profile" in claims_md
    assert text.count("| st-atte-regular-refined |") == 2  # tested on regular and on random


def test_figures_are_images(setup, evaluated) -> None:
    for name in ("qualitative.png", "table1.png"):
        image = mpimg.imread(setup["base"] / "report" / name)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 200, name
        assert image[..., :3].std() > 0.05, f"{name} is blank"


def test_missing_folder_wrong_preset_and_missing_split(setup, tmp_path) -> None:
    with pytest.raises(EvaluateError, match="(?s)no trained folder .*st-gru-random-refined.*croptrail train") as err:
        run(config(setup, experiments=[*EXPERIMENTS, "st-gru-random-refined", "t-gru-random"], out=str(tmp_path / "r")))
    # every missing training is named, each with a command that keeps the store paths given
    assert "for 2 of the" in str(err.value) and "--experiment t-gru-random --seed 0" in str(err.value)
    assert f"--raw {setup['raw']}" in str(err.value) and f"--sequences {setup['sequences']}" in str(err.value)
    with pytest.raises(EvaluateError, match="(?s)no trained folder .*t-atte-regular/seed1.*--seed 1"):
        run(config(setup, experiments=["t-atte-regular"], seeds=[0, 1], out=str(tmp_path / "r")))
    # a seed folder given as --checkpoints: the layout wanted is shown
    seed_dir = setup["checkpoints"] / "unet-random" / "seed0"
    with pytest.raises(
        EvaluateError, match=r"is itself a trained folder.*<checkpoints>/<experiment>/seed<k>/model.json"
    ):
        run(config(setup, experiments=["unet-random"], checkpoints=str(seed_dir), out=str(tmp_path / "r")))
    assert not (tmp_path / "r").exists()
    moved = tmp_path / "checkpoints"
    shutil.copytree(setup["checkpoints"] / "unet-random", moved / "unet-random")
    meta = json.loads((moved / "unet-random" / "seed0" / "model.json").read_text())
    meta["preset"] = "glasshouse"
    (moved / "unet-random" / "seed0" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(EvaluateError, match="trained for the 'glasshouse' preset"):
        run(config(setup, experiments=["unet-random"], checkpoints=str(moved), out=str(tmp_path / "r")))
    with pytest.raises(EvaluateError, match="no split 'test'"):
        run(config(setup, experiments=["unet-random"], split="test", out=str(tmp_path / "r")))


def test_params_experiments_match_the_dvc_train_matrix() -> None:
    root = Path(__file__).resolve().parents[1]
    params = yaml.safe_load((root / "params.yaml").read_text())
    dvc = yaml.safe_load((root / "dvc.yaml").read_text())
    assert dvc["stages"]["train"]["matrix"]["experiment"] == "${evaluate.experiments}"
    assert "--experiment ${item.experiment}" in dvc["stages"]["train"]["cmd"]
    assert "--out checkpoints/${item.preset}/${item.experiment}" in " ".join(dvc["stages"]["train"]["cmd"].split())
    evaluate = stage_config("evaluate", EvaluateConfig, root / "params.yaml")
    assert evaluate.experiments == params["evaluate"]["experiments"]
    assert dvc["stages"]["train"]["matrix"]["seed"] == "${train.seeds}"
    assert "--seed ${item.seed}" in dvc["stages"]["train"]["cmd"]
    assert "train.seeds" in dvc["stages"]["evaluate"]["do"]["params"]
    # every train key but the seed list is a dependency of each training (adding a seed retrains nothing else)
    tracked = {p.removeprefix("train.") for p in dvc["stages"]["train"]["params"]}
    assert tracked == set(params["train"]) - {"seeds"}, "dvc.yaml train params must list every train key but seeds"
    paper = yaml.safe_load((root / "params-paper.yaml").read_text())
    assert set(paper["train"]) == set(params["train"]), (
        "params-paper.yaml's train keys must be params.yaml's (DVC tracks them)"
    )


@pytest.mark.slow
def test_cli_evaluate(setup, tmp_path) -> None:
    result = CliRunner().invoke(
        app,
        [
            "evaluate",
            "--experiments",
            "unet-random,st-atte-random-refined",
            "--raw",
            str(setup["raw"]),
            "--sequences",
            str(setup["sequences"]),
            "--registration",
            str(setup["registration"]),
            "--checkpoints",
            str(setup["checkpoints"]),
            "--out",
            str(tmp_path / "report"),
            "--metrics",
            str(tmp_path / "m.json"),
            "--device",
            "cpu",
            "--panels",
            "1",
            "--seeds",
            "0,1",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "Table I" in result.output and (tmp_path / "report" / "tables.md").exists()
    assert json.loads((tmp_path / "m.json").read_text())["table1"]["st-atte"]["seeds"] == 2
    # without --seeds: the params file's train.seeds (the DVC matrix's)
    params = tmp_path / "params.yaml"
    params.write_text("train:\n  seeds: [1]\n")
    result = CliRunner().invoke(
        app,
        [
            "evaluate",
            "--experiments",
            "unet-random",
            "--raw",
            str(setup["raw"]),
            "--sequences",
            str(setup["sequences"]),
            "--checkpoints",
            str(setup["checkpoints"]),
            "--out",
            str(tmp_path / "report"),
            "--metrics",
            str(tmp_path / "m.json"),
            "--device",
            "cpu",
            "--panels",
            "0",
            "--params",
            str(params),
        ],
    )
    assert result.exit_code == 0, result.output
    assert list(json.loads((tmp_path / "report" / "results.json").read_text())["evaluations"]) == [
        "unet-random/seed1@random"
    ]
    assert json.loads((tmp_path / "m.json").read_text())["table1"]["unet"]["mean"] is not None


def test_paper_params_validate_and_copy_the_other_sections() -> None:
    from pipeline.params import SECTIONS, read_params, section_model

    root = Path(__file__).resolve().parents[1]
    paper, _ = read_params(root / "params-paper.yaml")
    default, _ = read_params(root / "params.yaml")
    assert set(paper) == set(default)
    for section in paper:
        assert section in SECTIONS
        stage_config(section, section_model(section), root / "params-paper.yaml")  # every section validates
    for section in set(paper) - {"simulate", "train", "evaluate"}:
        assert paper[section] == default[section], (
            f"params-paper.yaml's {section!r} section differs from params.yaml's: copy it over (only simulate, train "
            "and evaluate are paper-specific)"
        )
    train = stage_config("train", section_model("train"), root / "params-paper.yaml")
    assert (train.width, train.size, train.epochs, train.val_every, train.steps) == (1.0, (640, 480), 500, 5, None)
    assert (
        paper["sequences"]["spacings"]["random"].get("variants", 1) == 1
    )  # the paper: one sequence per labelled frame
    from stages.evaluate.config import PAPER_EXPERIMENTS

    assert paper["evaluate"]["experiments"] == PAPER_EXPERIMENTS


# ------------------------------------------------------------------------------------- seeds and intervals
@pytest.mark.slow
def test_seeds_are_averaged_and_intervals_are_paired_bootstraps(setup, seeded) -> None:
    tables = seeded.tables
    unit = tables.table1["st-atte"]
    assert unit.seeds == [0, 1] and len(seeded.evaluations) == 6
    scores = [ev.wiou for ev in unit.evaluations]
    est = tables.cell(unit)
    assert est.mean == pytest.approx(np.mean(scores)) and est.sd == pytest.approx(np.std(scores, ddof=1))
    assert est.lo <= est.mean + 1e-12 and est.hi >= est.mean - 1e-12
    same = tables.diff(unit, unit)
    assert (same.mean, same.lo, same.hi) == (0.0, 0.0, 0.0) and not same.excludes_zero  # paired: identical resamples

    # recompute the ST-Atte minus UNet interval from per_image.npz, as the report documents it: per-seed scores on
    # all eval images, paired by seed; one eval recording here, so only the seed level varies (t with S - 1 dof)
    results = json.loads((setup["base"] / "report2" / "results.json").read_text())
    data = np.load(setup["base"] / "report2" / "per_image.npz")
    n = len(data["images_frame"])
    assert results["bootstrap"]["blocks"] == len(set(data["images_recording"].tolist())) == 1

    def per_seed(name: str) -> np.ndarray:
        out = []
        for seed in (0, 1):
            key = f"{name}/seed{seed}@random"
            arrays = results["per_image_counts"]["arrays"][key]
            m = np.zeros((n, 3, 3))
            np.add.at(m, data[arrays["images"]], data[arrays["matrices"]])
            m = m.sum(0)
            tp = np.diagonal(m)
            union = m.sum(0) + m.sum(1) - tp
            iou = np.where(union > 0, tp / np.maximum(union, 1), 0.0)
            w = np.array(results["evaluations"][key]["class_weights"]) * (union > 0)
            out.append((w * iou).sum() / w.sum())
        return np.array(out)

    diff = per_seed("st-atte-random-refined") - per_seed("unet-random")
    half = scipy.stats.t.ppf(0.975, 1) * np.std(diff, ddof=1) / np.sqrt(2)
    delta = results["tables"]["table1"]["st-atte"]["delta_bl"]
    assert delta["mean"] == pytest.approx(100 * diff.mean(), abs=0.006)
    assert (delta["lo"], delta["hi"]) == (
        pytest.approx(100 * (diff.mean() - half), abs=0.006),
        pytest.approx(100 * (diff.mean() + half), abs=0.006),
    )
    assert delta["df"] == pytest.approx(1.0) and not delta["decidable"]  # 2 seeds: nothing can be decided
    text = (setup["base"] / "report2" / "tables.md").read_text()
    assert "| UNet (BL) |" in text and "| 2 |" in text  # seeds column
    assert "ST-Atte − T-Atte" in text


def test_marks_only_differences_whose_interval_excludes_zero() -> None:
    from models.trained.scoring import Estimate
    from stages.evaluate.tables import fmt_cell, fmt_diff

    assert fmt_diff(Estimate(0.05, 0.02, 0.08, float("nan"), 2)) == "**+5.0 ± 3.0**"
    assert fmt_diff(Estimate(0.01, -0.02, 0.04, float("nan"), 2)) == "+1.0 ± 3.0"
    assert fmt_cell(Estimate(0.453, 0.43, 0.49, 0.01, 3)) == "45.3 ± 3.0"


# --------------------------------------------------------------------------------------------- guards
@pytest.mark.slow
def test_training_split_needs_the_in_sample_flag_and_the_titles_say_so(setup, tmp_path) -> None:
    with pytest.raises(
        EvaluateError, match=r"split 'train' is one the models were trained or validated on.*--in-sample"
    ):
        run(
            config(
                setup,
                experiments=["unet-random"],
                split="train",
                out=str(tmp_path / "r"),
                metrics=str(tmp_path / "m.json"),
            )
        )
    assert not (tmp_path / "r").exists() and not (tmp_path / "m.json").exists()
    summary = run(
        config(
            setup,
            experiments=["unet-random"],
            split="val",
            in_sample=True,
            out=str(tmp_path / "r"),
            metrics=str(tmp_path / "m.json"),
        )
    )
    text = (tmp_path / "r" / "tables.md").read_text()
    assert text.splitlines()[0].startswith("# ") and "IN-SAMPLE" in text.splitlines()[0] and "'val'" in text
    assert json.loads((tmp_path / "m.json").read_text())["in_sample"] is True and summary.tables.in_sample


def test_models_from_other_stores_are_refused(setup, tmp_path) -> None:
    moved = tmp_path / "checkpoints"
    for name in ("unet-random", "t-atte-random"):
        shutil.copytree(setup["checkpoints"] / name / "seed0", moved / name / "seed0")
    path = moved / "t-atte-random" / "seed0" / "model.json"
    meta = json.loads(path.read_text())
    meta["provenance"]["sequences_fingerprint"] = "0123456789abcdef"
    path.write_text(json.dumps(meta))
    with pytest.raises(
        EvaluateError,
        match=r"refusing to evaluate 1 model\(s\) trained on other stores.*t-atte-random"
        r".*0123456789abcdef.*Re-train",
    ) as info:
        run(
            config(
                setup,
                experiments=["unet-random", "t-atte-random"],
                checkpoints=str(moved),
                out=str(tmp_path / "r"),
                metrics=str(tmp_path / "m.json"),
            )
        )
    assert "unet-random" not in str(info.value)
    assert not (tmp_path / "r").exists() and not (tmp_path / "m.json").exists()


def test_eval_split_without_labelled_frames(setup, tmp_path) -> None:
    from stages.sequences import SequencesConfig
    from stages.sequences import run as sequences

    empty = tmp_path / "sequences.zarr"
    sequences(
        SequencesConfig.model_validate(
            {
                "raw": str(setup["raw"]),
                "out": str(empty),
                "spacings": {"regular": {"delta_max": 1}, "random": {"delta_max": 6, "variants": 2}},
                "splits": {"by": "recording", "fractions": {"train": 0.5, "val": 0.5, "eval": 0.0}},
            }
        ),
    )
    with pytest.raises(EvaluateError, match=r"split 'eval' of .*holds no labelled frame.*splits"):
        run(
            config(
                setup,
                experiments=["unet-random"],
                sequences=str(empty),
                out=str(tmp_path / "r"),
                metrics=str(tmp_path / "m.json"),
            )
        )
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("seeds", "message"), [([], "evaluate.seeds is empty"), ([0, 1, 0], r"seed\(s\) \[0\] more than once")]
)
def test_bad_seed_lists(seeds, message) -> None:
    from pipeline.params import ParamsError

    with pytest.raises(ParamsError, match=message):
        stage_config("evaluate", EvaluateConfig, None, {"seeds": seeds})
