"""Coverage of the evaluate intervals on synthetic score tables with a known truth (tests/test_scoring.py's world).

Prints, per (seeds, eval recordings), how often a nominal 95 % interval covers the truth over repeated draws of
seeds and eval recordings: the two-level t interval of ``models.trained.scoring.SeedBlockBootstrap`` (cells and
paired differences) beside a percentile interval of the same crossed seed x block resamples.

    .venv/bin/python benchmarks/bench_intervals.py [--trials 400]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_scoring import _draw, _truth  # noqa: E402  (the synthetic world is the test's)

from models.trained.scoring import SeedBlockBootstrap, percentile_interval  # noqa: E402

WORLD = {"mu_a": 0.25, "mu_b": 0.22, "sd_seed": 0.03, "sd_block": 0.03, "sd_inter": 0.01, "sd_image": 0.02}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=400)
    parser.add_argument("--resamples", type=int, default=300)
    args = parser.parse_args()
    truth_a, truth_b = _truth(WORLD["mu_a"], WORLD["sd_seed"]), _truth(WORLD["mu_b"], WORLD["sd_seed"])
    print(f"{'seeds':>5} {'recs':>4} {'t cell':>7} {'t diff':>7} {'pct cell':>8}")
    for seeds, blocks in ((3, 4), (5, 4), (3, 8), (8, 6)):
        rng = np.random.default_rng(99)
        cell = diff = pct = 0
        for trial in range(args.trials):
            a, b = _draw(rng, WORLD, seeds, blocks, per_block=10)
            boot = SeedBlockBootstrap(sorted(set(a.evaluations[0].images)), args.resamples, trial, 0.95, "miou")
            e, d = boot.estimate(a), boot.difference(a, b)
            cell += e.lo <= truth_a <= e.hi
            diff += d.lo <= truth_a - truth_b <= d.hi
            per_seed = boot._pieces(a)[1]  # [S, R]
            draws = rng.integers(0, seeds, size=(args.resamples, seeds))
            lo, hi = percentile_interval(per_seed[draws, np.arange(args.resamples)[:, None]].mean(1), 0.95)
            pct += lo <= truth_a <= hi
        n = args.trials
        print(f"{seeds:>5} {blocks:>4} {cell / n:>7.3f} {diff / n:>7.3f} {pct / n:>8.3f}")


if __name__ == "__main__":
    main()
