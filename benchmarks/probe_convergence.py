"""Size a training budget by measuring where the validation curves flatten: one long run per experiment, read as
every shorter budget with the same schedule.

With a StepLR schedule that decays every ``--decay-steps`` (a fixed number of steps, not a share of the budget), the
first B steps of a long run are exactly a B-step run of the same seed, so one run of ``--steps`` answers "would a
budget of B have converged?" for every B up to it, by the rule of ``models/trained/convergence.py``. The budget of
params-bench.yaml was chosen this way (its header gives the figures). Run it in a checkout whose params.yaml is the
profile to size, after its data stages (``dvc repro register``):

    .venv/bin/python benchmarks/probe_convergence.py --out /tmp/probe \\
        field:st-atte-random-refined field:unet-random glasshouse:t-gru-random glasshouse:unet-random
    .venv/bin/python benchmarks/probe_convergence.py --read /tmp/probe          # the table again, no training

Two experiments train side by side (one thread each), as benchmarks/run_profile.py runs the profile.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.trained.convergence import assess  # noqa: E402


def _train(item: str, out: Path, steps: int, decay: int, every: int) -> tuple[str, int]:
    preset, _, experiment = item.partition(":")
    folder = out / preset / experiment
    command = [
        str(Path(sys.executable).parent / "croptrail"),
        "train",
        "--preset",
        preset,
        "--experiment",
        experiment,
        "--seed",
        "0",
        "--steps",
        str(steps),
        "--decay-steps",
        str(decay),
        "--val-every-steps",
        str(every),
        "--threads",
        "1",
        "--out",
        str(folder),
    ]
    out.mkdir(parents=True, exist_ok=True)
    with (out / f"{preset}-{experiment}.log").open("w") as log:
        code = subprocess.run(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=os.environ).returncode
    return item, code


def verdicts(steps: list[int], values: list[float], budgets: list[int]) -> list[str]:
    """``B:Y+0.3`` (converged, gain over the last third in points) or ``B:n+2.1`` per budget the run reached."""
    shown = []
    for budget in budgets:
        history = [{"step": s, "metrics": {"m": v}} for s, v in zip(steps, values, strict=True) if s <= budget]
        if not history or history[-1]["step"] < budget:
            shown.append(f"{budget}:-")
            continue
        verdict = assess(history, "m")
        gain = 100 * (verdict.final_gain or 0.0)
        shown.append(f"{budget}:{'Y' if verdict.converged else 'n'}{gain:+.1f}")
    return shown


def report(out: Path, budgets: list[int]) -> None:
    for path in sorted(out.glob("*/*/model.json")):
        curve = json.loads(path.read_text())["convergence"]
        steps, values = curve["steps"], curve["values"]
        best = max(values)
        name = f"{path.parent.parent.name}/{path.parent.name}"
        shown = " ".join(verdicts(steps, values, budgets))
        print(f"{name:40s} best {100 * best:.1f} @ {steps[values.index(best)]} | {shown}")
        print(f"{'':40s} curve: {' '.join(f'{100 * v:.0f}' for v in values)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("items", nargs="*", help="PRESET:EXPERIMENT to train (seed 0)")
    parser.add_argument("--out", type=Path, help="folder for the probe trainings")
    parser.add_argument("--read", type=Path, help="only print the table of probes already in this folder")
    parser.add_argument("--steps", type=int, default=720)
    parser.add_argument("--decay-steps", type=int, default=60)
    parser.add_argument("--val-every-steps", type=int, default=40)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    budgets = list(range(3 * args.val_every_steps * 2, args.steps + 1, 2 * args.val_every_steps))
    if args.read is not None:
        report(args.read, budgets)
        return
    if args.out is None or not args.items:
        sys.exit("give --out FOLDER and PRESET:EXPERIMENT items to train (or --read FOLDER)")
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        runs = [
            pool.submit(_train, item, args.out, args.steps, args.decay_steps, args.val_every_steps)
            for item in args.items
        ]
        for run in runs:
            item, code = run.result()
            print(f"{item}: {'ok' if code == 0 else f'FAILED ({code}), see its log in {args.out}'}", flush=True)
    report(args.out, budgets)


if __name__ == "__main__":
    main()
