"""Run the whole DVC pipeline with its trainings side by side, one per core, and record the run for publishing.

``dvc repro`` runs one stage at a time and holds the repository lock throughout, so a profile of ~100
single-threaded trainings would use one of this machine's two cores (and two ``dvc repro`` processes refuse each
other's lock). Two one-thread trainings side by side get more steps per second out of the two cores than one
two-thread training (measured before the benchmark run: README "Results"), so this runner does what ``dvc repro``
would, in that order: the data stages through ``dvc repro``; then every
training and ablation stage that DVC reports as changed, each by its own ``cmd`` from dvc.yaml, ``--jobs`` at a
time, recorded with ``dvc commit`` every ten minutes (so a run cut short resumes where it stopped, from DVC's
cache); then ``dvc repro`` for the rest (evaluate, robustness, predict), which finds the trainings up to
date. ``reports/run.json`` gets the commit, start and wall time, as ``make run`` writes it.

    cp params-bench.yaml params.yaml && .venv/bin/python benchmarks/run_profile.py --jobs 2
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAINING_STAGES = ("train", "train_ablations")
DATA_STAGES = ("simulate", "extract", "refine", "sequences", "register")
#: Seconds between the `dvc commit`s that record finished trainings (a run cut short loses at most this much).
COMMIT_EVERY_S = 600


def _dvc(*args: str) -> str:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}"}
    result = subprocess.run(["dvc", *args], cwd=ROOT, env=env, capture_output=True, text=True)
    if result.returncode != 0:
        sys.exit(f"dvc {' '.join(args)} failed ({result.returncode}):\n{result.stdout}{result.stderr}")
    return result.stdout


def changed_trainings() -> list[tuple[str, str]]:
    """(stage name, command) of every training stage that DVC would run, in dvc.yaml's order."""
    from dvc.repo import Repo

    with Repo(str(ROOT)) as repo:
        stages = [s for s in repo.index.stages if s.addressing.split("@")[0] in TRAINING_STAGES]
        status = repo.status(targets=[s.addressing for s in stages])
        return [(s.addressing, str(s.cmd)) for s in stages if s.addressing in status]


def _run_training(name: str, cmd: str, logs: Path) -> tuple[str, int, float]:
    started = time.monotonic()
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}"}
    with (logs / f"{name.replace('@', '_')}.log").open("w") as log:
        code = subprocess.run(cmd, shell=True, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT).returncode
    return name, code, time.monotonic() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2, help="trainings side by side (one torch thread each)")
    args = parser.parse_args()
    if args.jobs < 1:
        sys.exit(f"--jobs {args.jobs}: give at least 1")
    start, started = time.time(), datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    print(f"[{started}] data stages: dvc repro {' '.join(DATA_STAGES)}", flush=True)
    _dvc("repro", *DATA_STAGES)
    todo = changed_trainings()
    logs = ROOT / "reports" / "run_profile"
    logs.mkdir(parents=True, exist_ok=True)
    print(f"{len(todo)} training stage(s) to run, {args.jobs} at a time; logs in {logs.relative_to(ROOT)}/", flush=True)
    failed: list[str] = []
    uncommitted: list[str] = []
    last_commit = time.monotonic()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        queue = list(todo)
        running: set[Future[tuple[str, int, float]]] = set()
        done_count = 0
        while queue or running:
            while queue and len(running) < args.jobs:
                name, cmd = queue.pop(0)
                running.add(pool.submit(_run_training, name, cmd, logs))
            finished, running = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                name, code, seconds = future.result()
                done_count += 1
                (uncommitted if code == 0 else failed).append(name)
                elapsed = (time.time() - start) / 60
                state = "ok" if code == 0 else f"FAILED ({code})"
                print(f"  {done_count}/{len(todo)} {name}: {state} in {seconds:.0f} s ({elapsed:.1f} min)", flush=True)
            # one `dvc commit` for every training finished in the last COMMIT_EVERY_S (each call re-hashes the
            # stores the trainings read), after the next trainings have started so that no core waits for it
            if uncommitted and (time.monotonic() - last_commit > COMMIT_EVERY_S or not (queue or running)):
                while queue and len(running) < args.jobs:
                    name, cmd = queue.pop(0)
                    running.add(pool.submit(_run_training, name, cmd, logs))
                _dvc("commit", "--force", *uncommitted)
                print(f"  recorded in dvc.lock: {len(uncommitted)} training(s)", flush=True)
                uncommitted, last_commit = [], time.monotonic()
    if failed:
        sys.exit(f"{len(failed)} training(s) failed: {', '.join(failed)}; see their logs in {logs}")
    print("the rest: dvc repro", flush=True)
    _dvc("repro")
    record = {
        "commit": commit,
        "command": f"cp params-bench.yaml params.yaml && benchmarks/run_profile.py --jobs {args.jobs}",
        "started": started,
        "wall_time_s": round(time.time() - start),
    }
    (ROOT / "reports" / "run.json").write_text(json.dumps(record) + "\n")
    print(f"done in {(time.time() - start) / 60:.1f} min; reports/run.json written", flush=True)


if __name__ == "__main__":
    main()
