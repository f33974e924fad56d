"""The shared scoring core: the two-level (seeds x eval blocks) interval has the coverage it claims.

Synthetic score tables whose truth is known: every image's confusion matrix is ``N [[1-e, e], [e, 1-e]]`` (two
balanced classes, error rate ``e``), for which the data-set-level IoU of both classes, and so the mIoU, is
``f(ē) = (1 - ē) / (1 + ē)`` of the mean error rate. The error rate of an image is
``μ + a_seed + b_block + c_seed,block + ε_image``: a training (seed) effect, an eval-recording effect shared by every
model (hard recordings are hard for all), their interaction and image noise. The target of a cell is what an
infinite eval set and infinitely many seeds would give, ``E_a f(μ + a)``; that of a difference the difference of two
such targets. Over repeated draws of seeds *and* eval recordings, a 95 % interval must cover it 90-99 % of the time.
"""

from __future__ import annotations

import numpy as np
import pytest

from models.trained.scoring import (
    MIN_SEEDS,
    Evaluation,
    ScoringError,
    SeedBlockBootstrap,
    Unit,
    image_blocks,
    percentile_interval,
)

PIXELS = 20_000


def _f(e: np.ndarray | float) -> np.ndarray:
    return (1 - np.asarray(e)) / (1 + np.asarray(e))


def _truth(mu: float, sd_seed: float) -> float:
    """``E_a f(mu + a)``, a ~ N(0, sd_seed), by Gauss-Hermite quadrature."""
    x, w = np.polynomial.hermite_e.hermegauss(40)
    return float((w * _f(mu + sd_seed * x)).sum() / w.sum())


def _evaluation(name: str, seed: int, errors: np.ndarray, images: list[tuple[str, int]]) -> Evaluation:
    e = np.clip(errors, 0.01, 0.99)
    right, wrong = np.round(PIXELS * (1 - e)).astype(np.int64), np.round(PIXELS * e).astype(np.int64)
    matrices = np.stack([np.stack([right, wrong], -1), np.stack([wrong, right], -1)], -2)
    return Evaluation(name, name, "random", "random", None, ["a", "b"], [1.0, 1.0], matrices, list(images), seed=seed)


@pytest.fixture(scope="module")
def world() -> dict[str, float]:
    return {"mu_a": 0.25, "mu_b": 0.22, "sd_seed": 0.03, "sd_block": 0.03, "sd_inter": 0.01, "sd_image": 0.02}


def _draw(rng: np.random.Generator, w: dict[str, float], seeds: int, blocks: int, per_block: int) -> list[Unit]:
    """Units A and B (independent trainings) tested on the same freshly drawn eval recordings."""
    images = [(f"rec{g}", 6 * i) for g in range(blocks) for i in range(per_block)]
    block_effect = np.repeat(rng.normal(0, w["sd_block"], blocks), per_block)
    units = []
    for name, mu in (("A", w["mu_a"]), ("B", w["mu_b"])):
        evs = []
        for s in range(seeds):
            inter = np.repeat(rng.normal(0, w["sd_inter"], blocks), per_block)
            e = mu + rng.normal(0, w["sd_seed"]) + block_effect + inter + rng.normal(0, w["sd_image"], len(images))
            evs.append(_evaluation(name, s, e, images))
        units.append(Unit(evs))
    return units


@pytest.mark.slow
@pytest.mark.parametrize(("seeds", "blocks"), [(5, 4), (3, 8), (8, 6)])
def test_two_level_interval_covers_the_truth(world: dict[str, float], seeds: int, blocks: int) -> None:
    rng = np.random.default_rng(1234 + seeds * 10 + blocks)
    truth_a, truth_b = _truth(world["mu_a"], world["sd_seed"]), _truth(world["mu_b"], world["sd_seed"])
    hits = {"cell": 0, "diff": 0}
    trials = 300
    for trial in range(trials):
        a, b = _draw(rng, world, seeds, blocks, per_block=10)
        boot = SeedBlockBootstrap(sorted({im for ev in a.evaluations for im in ev.images}), 300, trial, 0.95, "miou")
        cell, diff = boot.estimate(a), boot.difference(a, b)
        hits["cell"] += cell.lo <= truth_a <= cell.hi
        hits["diff"] += diff.lo <= truth_a - truth_b <= diff.hi
    for what, count in hits.items():
        assert 0.90 <= count / trials <= 0.99, f"{what}: coverage {count / trials:.3f} with {seeds} seeds, {blocks}"


def test_a_percentile_interval_of_the_same_resamples_undercovers(world: dict[str, float]) -> None:
    """Why the t interval: a percentile interval of resampled seeds and blocks, with 5 seeds and 4 recordings,
    covers far less than 95 % (the control that shows the test above can fail)."""
    rng = np.random.default_rng(7)
    truth = _truth(world["mu_a"], world["sd_seed"])
    hits, trials = 0, 200
    for trial in range(trials):
        a, _ = _draw(rng, world, 5, 4, per_block=10)
        boot = SeedBlockBootstrap(sorted(set(a.evaluations[0].images)), 300, trial, 0.95, "miou")
        full = boot._pieces(a)[0]
        seed_draws = rng.integers(0, len(full), size=(300, len(full)))
        per_seed = boot._pieces(a)[1]  # [S, R]
        crossed = per_seed[seed_draws, np.arange(300)[:, None]].mean(1)
        lo, hi = percentile_interval(crossed, 0.95)
        hits += lo <= truth <= hi
    assert hits / trials < 0.88


def test_differences_are_paired_by_block() -> None:
    """A shared recording effect cancels in a difference: its interval is far narrower than either cell's."""
    rng = np.random.default_rng(0)
    w = {"mu_a": 0.25, "mu_b": 0.20, "sd_seed": 0.002, "sd_block": 0.08, "sd_inter": 0.0, "sd_image": 0.002}
    a, b = _draw(rng, w, 4, 6, 10)
    boot = SeedBlockBootstrap(sorted(set(a.evaluations[0].images)), 500, 0, 0.95, "miou")
    assert boot.difference(a, b).half < 0.25 * min(boot.estimate(a).half, boot.estimate(b).half)
    assert boot.difference(a, b).marked


def test_few_seeds_recordings_or_images_mark_nothing() -> None:
    rng = np.random.default_rng(0)
    w = {"mu_a": 0.3, "mu_b": 0.1, "sd_seed": 0.001, "sd_block": 0.001, "sd_inter": 0.0, "sd_image": 0.001}
    for seeds, blocks, per_block, needle in ((2, 4, 10, "2 seeds"), (4, 1, 40, "1 eval recording"), (4, 2, 5, "10")):
        a, b = _draw(rng, w, seeds, blocks, per_block)
        boot = SeedBlockBootstrap(sorted(set(a.evaluations[0].images)), 200, 0, 0.95, "miou")
        diff = boot.difference(a, b)
        assert not diff.decidable and not diff.marked and needle in diff.reason, (seeds, blocks, diff.reason)
    a, b = _draw(rng, w, MIN_SEEDS, 4, 10)
    boot = SeedBlockBootstrap(sorted(set(a.evaluations[0].images)), 200, 0, 0.95, "miou")
    assert boot.difference(a, b).marked


def test_experiments_with_different_seeds_pair_on_the_shared_ones_or_are_refused() -> None:
    rng = np.random.default_rng(0)
    w = {"mu_a": 0.3, "mu_b": 0.1, "sd_seed": 0.01, "sd_block": 0.01, "sd_inter": 0.0, "sd_image": 0.01}
    a, b = _draw(rng, w, 5, 4, 10)
    boot = SeedBlockBootstrap(sorted(set(a.evaluations[0].images)), 100, 0, 0.95, "miou")
    three = Unit(b.evaluations[:3])
    diff = boot.difference(a, three)
    assert diff.seeds == 3
    pairs = zip(a.evaluations[:3], three.evaluations, strict=True)
    expected = np.mean([x.score("miou") - y.score("miou") for x, y in pairs])
    assert diff.mean == pytest.approx(expected)
    assert boot.estimate(a).seeds == 5
    other = Unit([*(Evaluation(**{**ev.__dict__, "seed": ev.seed + 10}) for ev in b.evaluations[:3])])
    with pytest.raises(
        ScoringError, match=r"share no training seed: A seeds \[0, 1, 2, 3, 4\]; B seeds \[10, 11, 12\]"
    ):
        boot.difference(a, other)


def test_blocks_follow_recordings_or_runs_of_frames() -> None:
    images = [("b", 3), ("a", 0), ("a", 6), ("a", 12), ("b", 9), ("a", 18), ("b", 15)]
    assert list(image_blocks(images, None)) == [1, 0, 0, 0, 1, 0, 1]
    assert list(image_blocks(images, 2)) == [2, 0, 0, 1, 2, 1, 3]
