"""kill -9 drill (issue 16 item 5): random kill points of extract, refine, register and train over a tiny simulated
data set; after each kill the previous output must be intact and the next run must succeed and leave nothing behind.

Per stage: one reference run writes the output (its files' digest, metadata aside, is "before") and times the write
(from the moment the output's lock appears to the end). Then, ``--kills`` times: the stage is started again, killed
with SIGKILL (the main process only, as ``kill -9 PID``) at a uniformly random moment of its write phase; the output
is checked (missing or unreadable = lost; byte-identical chunks = intact old; a killed run can also have finished its
rename: complete new); then the stage runs again to completion and the hidden left-overs beside the output are
counted (``.X.tmp-*``, ``.X.old-*``, ``*.writer.json``, ``.X.lock``). train writes its folder in place: it is killed
at a random moment of its run and the next run uses ``--resume`` (lost = the kill left a ``last.ckpt`` that does not
load, or the resumed run fails).

    .venv/bin/python benchmarks/drill_kill.py [--kills 20] [--stages extract,refine,register,train] [--seed 0]

Target: 0 lost outputs and 0 stale temporaries after the next run, for every stage.
"""

from __future__ import annotations

import argparse
import hashlib
import random
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CROPTRAIL = [sys.executable, "-m", "pipeline.cli"]


def croptrail(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    done = subprocess.run([*CROPTRAIL, *args], cwd=cwd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"croptrail {' '.join(args)} failed:\n{done.stderr[-3000:]}")
    return done


def digest(path: Path) -> str | None:
    """sha256 of every file under ``path`` (relative name + bytes; zarr.json by name only: it holds 'created')."""
    if not path.exists():
        return None
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(path)).encode())
        if f.name != "zarr.json" and f.suffix != ".png":  # plots embed their creation time
            h.update(f.read_bytes())
    return h.hexdigest()


def leftovers(folders: list[Path]) -> list[str]:
    found = []
    for folder in folders:
        if folder.is_dir():
            for p in folder.iterdir():
                if p.name.startswith(".") and (
                    ".tmp-" in p.name or ".old-" in p.name or p.name.endswith((".lock", ".writer.json"))
                ):
                    found.append(str(p))
    return sorted(found)


def valid_store(path: Path, kind: str) -> bool:
    check = f"from data_schema import open_store; s = open_store({str(path)!r}, {kind!r}); print(len(s.groups))"
    return subprocess.run([sys.executable, "-c", check], capture_output=True).returncode == 0


def loads(ckpt: Path) -> bool:
    check = f"import torch; torch.load({str(ckpt)!r}, map_location='cpu', weights_only=False)"
    return subprocess.run([sys.executable, "-c", check], capture_output=True).returncode == 0


@dataclass
class Stage:
    name: str
    args: list[str]
    outputs: list[tuple[Path, str]]  # (path, store kind or 'folder')
    resume_args: list[str] = field(default_factory=list)

    @property
    def main(self) -> Path:
        return self.outputs[0][0]


@dataclass
class Row:
    stage: str
    kills: int = 0
    missed: int = 0
    intact_old: int = 0
    complete_new: int = 0
    lost: int = 0
    next_run_failed: int = 0
    stale_after_next: int = 0
    notes: list[str] = field(default_factory=list)


def wait_lock(proc: subprocess.Popen[Any], lock: Path) -> float | None:
    start = time.perf_counter()
    while proc.poll() is None:
        if lock.exists():
            return time.perf_counter() - start
        time.sleep(0.002)
    return None


def drill(stage: Stage, kills: int, rng: random.Random, cwd: Path) -> Row:
    row = Row(stage.name)
    in_place = stage.name == "train"
    lock = stage.main.with_name(f".{stage.main.name}.lock")
    t0 = time.perf_counter()
    proc = subprocess.Popen([*CROPTRAIL, *stage.args], cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t_lock = wait_lock(proc, lock) if not in_place else 0.0
    proc.wait()
    window = (time.perf_counter() - t0) - (t_lock or 0.0)
    if proc.returncode != 0:
        raise SystemExit(f"reference run of {stage.name} failed")
    before = {p: digest(p) for p, _ in stage.outputs}
    folders = sorted({p.parent for p, _ in stage.outputs} | ({stage.main} if in_place else set()))
    for _ in range(kills):
        proc = subprocess.Popen(
            [*CROPTRAIL, *stage.args], cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True
        )
        if in_place:
            time.sleep(rng.uniform(0.3, 1.0) * window)  # train: anywhere from its imports to its end
        elif wait_lock(proc, lock) is None:
            row.missed += 1
            continue
        else:
            time.sleep(rng.uniform(0.0, window))
        proc.kill()
        proc.wait()
        if proc.returncode != -9:
            row.missed += 1
        else:
            row.kills += 1
        if in_place:
            last = stage.main / "last.ckpt"
            if last.exists() and not loads(last):
                row.lost += 1
                row.notes.append("last.ckpt left unloadable")
            args = stage.resume_args
        else:
            args = stage.args
            states = []
            for path, kind in stage.outputs:
                ok = path.exists() and (kind == "folder" or valid_store(path, kind))
                states.append("lost" if not ok else "old" if digest(path) == before[path] else "new")
            if "lost" in states:
                row.lost += 1
                row.notes.append(f"outputs {states}")
            elif all(s == "old" for s in states):
                row.intact_old += 1
            else:
                row.complete_new += 1
        done = subprocess.run([*CROPTRAIL, *args], cwd=cwd, capture_output=True, text=True)
        if done.returncode != 0 or (in_place and not (stage.main / "model.json").exists()):
            row.next_run_failed += 1
            row.notes.append(done.stderr.strip().splitlines()[-1] if done.stderr.strip() else f"rc {done.returncode}")
        stale = leftovers(folders)
        row.stale_after_next += len(stale)
        if stale:
            row.notes.append(f"stale: {stale}")
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--stages", default="extract,refine,register,train")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="drill-kill-") as tmp:
        d = Path(tmp)
        croptrail(["simulate", "--recordings", "3", "--duration", "3", "--width", "64", "--height", "64"]
                  + ["--out", "bags"], d)  # fmt: skip
        extract = ["extract", "bags", "--out", "raw.zarr"]
        croptrail(extract, d)
        refine = ["refine", "--raw", "raw.zarr", "--out", "poses.zarr", "--report", "reports/refine", "--no-kiss-icp"]
        croptrail(refine, d)
        croptrail(["sequences", "--raw", "raw.zarr", "--out", "sequences.zarr"], d)
        register = ["register", "--raw", "raw.zarr", "--poses", "poses.zarr", "--sequences", "sequences.zarr"]
        register += ["--out", "registration.zarr"]
        train = ["train", "--model", "unet", "--spacing", "regular", "--raw", "raw.zarr", "--sequences"]
        train += ["sequences.zarr", "--out", "ckpt", "--size", "64x64", "--steps", "8", "--val-every-steps", "4"]
        train += ["--batch-size", "2", "--threads", "1", "--no-progress"]
        stages = {
            "extract": Stage("extract", extract, [(d / "raw.zarr", "raw")]),
            "refine": Stage("refine", refine, [(d / "poses.zarr", "poses"), (d / "reports/refine", "folder")]),
            "register": Stage("register", register, [(d / "registration.zarr", "registration")]),
            "train": Stage("train", train, [(d / "ckpt", "folder")], resume_args=[*train, "--resume"]),
        }
        rows = []
        for name in args.stages.split(","):
            started = time.perf_counter()
            rows.append(drill(stages[name], args.kills, rng, d))
            print(f"{name}: {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
    print(f"{'stage':9} {'kills':>5} {'missed':>6} {'old kept':>8} {'new done':>8} {'lost':>4} "
          f"{'next failed':>11} {'stale after next':>16}")  # fmt: skip
    for r in rows:
        print(
            f"{r.stage:9} {r.kills:5d} {r.missed:6d} {r.intact_old:8d} {r.complete_new:8d} {r.lost:4d} "
            f"{r.next_run_failed:11d} {r.stale_after_next:16d}"
        )
        for note in r.notes[:5]:
            print(f"    {r.stage}: {note}")
    met = all(r.lost == 0 and r.stale_after_next == 0 and r.next_run_failed == 0 for r in rows)
    print(f"target 0 lost outputs, 0 stale temporaries after the next run: {'met' if met else 'NOT met'}")


if __name__ == "__main__":
    main()
