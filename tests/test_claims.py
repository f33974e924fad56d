"""The claims table's verdict rules and its registered-profile check (stages/evaluate/claims.py, profile.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from models.trained.scoring import Estimate
from stages.evaluate.claims import INCONCLUSIVE, MISSING, NOT_REPRODUCED, REPRODUCED, Effect
from stages.evaluate.errors import EvaluateError
from stages.evaluate.profile import compare_profile


def _est(lo: float, hi: float, decidable: bool = True) -> Estimate:
    return Estimate((lo + hi) / 200, lo / 100, hi / 100, 0.01, 5, 0.0, 0.0, 4.0, decidable, "" if decidable else "x")


@pytest.mark.parametrize(
    ("kind", "threshold", "lo", "hi", "verdict"),
    [
        ("gain", 0.0, 0.5, 3.0, REPRODUCED),
        ("gain", 0.0, -3.0, -0.5, NOT_REPRODUCED),
        ("gain", 0.0, -1.0, 3.0, INCONCLUSIVE),
        ("no_gain", 1.0, -2.0, 0.8, REPRODUCED),
        ("no_gain", 1.0, 0.2, 2.0, NOT_REPRODUCED),
        ("no_gain", 1.0, -1.0, 1.5, INCONCLUSIVE),
        ("mixed", 2.0, -1.5, 1.5, REPRODUCED),
        ("mixed", 2.0, 2.5, 4.0, NOT_REPRODUCED),
        ("mixed", 2.0, 0.5, 3.0, INCONCLUSIVE),
        ("loss", 1.0, -4.0, -0.5, REPRODUCED),
        ("loss", 1.0, -0.5, 1.0, NOT_REPRODUCED),
        ("loss", 1.0, -2.0, 0.5, INCONCLUSIVE),
        ("at_most", 1.0, -0.8, 0.5, REPRODUCED),
        ("at_most", 1.0, -3.0, -1.5, NOT_REPRODUCED),
        ("at_most", 1.0, -1.5, 0.5, INCONCLUSIVE),
    ],
)
def test_verdict_rules(kind: str, threshold: float, lo: float, hi: float, verdict: str) -> None:
    effect = Effect(1, "x", kind, 1.0, _est(lo, hi), threshold=threshold)
    assert effect.verdict == verdict
    assert Effect(1, "x", kind, 1.0, _est(lo, hi, decidable=False), threshold=threshold).verdict == INCONCLUSIVE
    assert Effect(1, "x", kind, 1.0, None, ["t-gru-random"], threshold).verdict == MISSING


def test_registered_profile_or_not(tmp_path: Path) -> None:
    profile = tmp_path / "params-bench.yaml"
    profile.write_text("# fixed before the run\ntrain:\n  steps: 400\n  seeds: [0, 1, 2]\n")
    same = tmp_path / "params.yaml"
    same.write_text("train: {seeds: [0, 1, 2], steps: 400}  # layout and comments do not count\n")
    result = compare_profile(str(profile), str(same))
    assert result.registered and "the registered profile" in result.line() and result.sha256
    changed = tmp_path / "changed.yaml"
    changed.write_text("train: {seeds: [0, 1], steps: 400, lr: 0.01}\n")
    result = compare_profile(str(profile), str(changed))
    assert not result.registered
    assert "**not the registered profile**" in result.line()
    assert "train.seeds (run [0, 1], profile [0, 1, 2])" in result.line()
    assert "train.lr (run 0.01, profile '<unset>')" in result.line()
    assert compare_profile(None, str(same)).line().startswith("Run profile: not a registered profile")
    with pytest.raises(EvaluateError, match="cannot read the registered profile .*missing.yaml"):
        compare_profile(str(tmp_path / "missing.yaml"), str(same))


def test_the_benchmark_profile_is_the_one_described() -> None:
    """params-bench.yaml: every section validates, only simulate/sequences/train/evaluate/robustness differ from
    params.yaml, >= 5 seeds for the experiments of claims 1-2 and >= 3 for those of claims 3-4, the paper's 12
    experiments."""
    from pipeline.params import read_params, section_model, stage_config
    from stages.evaluate.config import PAPER_EXPERIMENTS

    root = Path(__file__).resolve().parents[1]
    bench, _ = read_params(root / "params-bench.yaml")
    default, _ = read_params(root / "params.yaml")
    assert set(bench) == set(default)
    for section in bench:
        stage_config(section, section_model(section), root / "params-bench.yaml")
    # robustness differs since the default run was cut to ST-Atte alone for its 30 minutes; the profile tests both
    for section in set(bench) - {"simulate", "sequences", "train", "evaluate", "robustness"}:
        assert bench[section] == default[section], section
    assert set(bench["robustness"]["experiments"]) == {"st-atte-random-refined", "st-gru-random-refined"}
    evaluate = stage_config("evaluate", section_model("evaluate"), root / "params-bench.yaml")
    assert sorted(evaluate.experiments + evaluate.ablations) == sorted(PAPER_EXPERIMENTS)
    assert len(bench["train"]["seeds"]) >= 5 and len(evaluate.ablation_seeds or []) >= 3
    assert evaluate.profile == "params-bench.yaml"
    assert compare_profile(str(root / "params-bench.yaml"), str(root / "params-bench.yaml")).registered


def test_dvc_trains_ablations_like_the_matrix() -> None:
    """train_ablations is the train matrix over evaluate.ablations x evaluate.ablation_seeds: same command, same
    tracked train keys (a key tracked by one and not the other would let the two disagree)."""
    import yaml

    root = Path(__file__).resolve().parents[1]
    stages = yaml.safe_load((root / "dvc.yaml").read_text())["stages"]
    train, ablations = stages["train"], stages["train_ablations"]
    assert ablations["params"] == train["params"] and ablations["cmd"] == train["cmd"]
    assert ablations["outs"] == train["outs"]
    assert ablations["matrix"] == {
        "preset": train["matrix"]["preset"],
        "experiment": "${evaluate.ablations}",
        "seed": "${evaluate.ablation_seeds}",
    }
    bench = yaml.safe_load((root / "params-bench.yaml").read_text())
    default = yaml.safe_load((root / "params.yaml").read_text())
    assert set(bench["train"]) == set(default["train"]), "params-bench.yaml must set every train key DVC tracks"


def _unit(name: str, converged: list[bool | None]) -> object:
    import numpy as np

    from models.trained.scoring import Evaluation, Unit

    matrices = np.tile(np.array([[5, 1], [1, 5]], np.int64), (2, 1, 1))
    return Unit(
        [
            Evaluation(
                name,
                "unet",
                "random",
                "random",
                None,
                ["bg", "fruit"],
                [1.0, 1.0],
                matrices,
                [("r", 0), ("r", 1)],
                seed=k,
                converged=c,
            )  # fmt: skip
            for k, c in enumerate(converged)
        ]
    )


def test_an_effect_resting_on_an_unconverged_training_is_inconclusive_and_names_it() -> None:
    from stages.evaluate.claims import Effect

    converged = (_unit("t-gru-random", [True, True, True]), _unit("unet-random", [True, True, True]))
    decided = Effect(1, "T-GRU − UNet", "gain", 2.9, _est(0.5, 3.0), cells=converged)  # type: ignore[arg-type]
    assert decided.verdict == REPRODUCED and decided.unconverged == []
    mixed = (_unit("t-gru-random", [True, False, None]), _unit("unet-random", [True, True, True]))
    held = Effect(1, "T-GRU − UNet", "gain", 2.9, _est(0.5, 3.0), cells=mixed)  # type: ignore[arg-type]
    assert held.verdict == INCONCLUSIVE
    assert held.unconverged == ["t-gru-random (seed 1, 2)"]
    assert mixed[0].convergence_text == "no (seed 1); unknown (seed 2)"  # type: ignore[attr-defined]
    assert converged[0].convergence_text == "yes"  # type: ignore[attr-defined]
