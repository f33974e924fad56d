"""kill -9 drill: random kill points of extract, refine, register and train over a tiny simulated
data set; after each kill the previous output must be intact and the next run must succeed and leave nothing behind.

Per stage: one reference run writes the output (its files' digest, metadata aside, is "before") and times its write
phase: from the moment the output's lock (``.X.lock``, every stage's, train's too) appears to the exit. Then, until
``--kills`` real kills happened: the stage is started again in its own process group, and once its lock appears it
is killed with SIGKILL at a uniformly random moment of [0, 0.9 x window]. A kill is *real* when the process was
still running when SIGKILL was sent (it then exits with -9); a run that ended before its kill point is an attempt
that *missed*: the window is shrunk to 0.9 x that run's own write phase and a new random point is drawn (the table
counts the attempts). Half of the real kills hit the main process only (``kill -9 PID``), half its whole process
group (``kill -9 -PGID``: workers, forkserver, manager die too); after a main-only kill the process group is given
``--grace`` seconds to exit by itself, and whatever still runs then is counted as *orphans* and killed.

After each kill the output is checked (missing or unreadable = lost; byte-identical chunks = intact old; a killed
run can also have finished its rename: complete new); then the stage runs again to completion and the hidden
left-overs beside the output are counted (``.X.tmp-*``, ``.X.old-*``, ``*.writer.json``, ``.X.lock``). train writes
its folder in place: it is killed during a fresh run and the next run uses ``--resume`` (lost = the kill left a
``last.ckpt`` that does not load, or the resumed run fails; *resumed* counts the next runs that continued from
``last.ckpt``). At the end no process may be left that names the drill's folder (``pgrep -f``).

    .venv/bin/python benchmarks/drill_kill.py [--kills 20] [--stages extract,refine,register,train] [--seed 0]

Target: 0 lost outputs and 0 stale temporaries after the next run, for every stage, with every kill real.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from data_schema import open_store
from data_schema.store import forget_opened

CROPTRAIL = [sys.executable, "-m", "pipeline.cli"]
#: a window shorter than this is not shrunk further (a run can always be slower than its reference)
MIN_WINDOW_S = 0.02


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
    forget_opened()  # validate what is on disk now, not what this process opened before
    try:
        open_store(path, kind)
    except Exception:  # any failure to open is a lost output here
        return False
    return True


def loads(ckpt: Path) -> bool:
    import torch  # late: only train's drill needs it

    try:
        torch.load(ckpt, map_location="cpu", weights_only=False)
    except Exception:  # torch raises several types for a damaged file
        return False
    return True


# --------------------------------------------------------------------------------------------- processes


def group_members(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # ended meanwhile
        if fields[0] != "Z" and int(fields[2]) == pgid:
            found.append(int(entry.name))
    return found


#: what the orphans were (command lines, shortened), for the table's notes
ORPHANS: dict[str, int] = {}


def _command(pid: int) -> str:
    try:
        words = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return "?"
    return " ".join(w if len(w) < 60 else w[:57] + "..." for w in words[1:4])


def reap(pgid: int, grace: float) -> int:
    """Wait up to ``grace`` s for the group to end by itself; kill what is left. Returns how many were left."""
    deadline = time.perf_counter() + grace
    while (left := group_members(pgid)) and time.perf_counter() < deadline:
        time.sleep(0.05)
    for pid in left:
        command = _command(pid)
        ORPHANS[command] = ORPHANS.get(command, 0) + 1
    if left:
        for _ in range(100):
            try:
                os.killpg(pgid, signal.SIGKILL)
            except ProcessLookupError:
                break
            if not group_members(pgid):
                break
            time.sleep(0.05)
    return len(left)


def start(args: list[str], cwd: Path, **kwargs: Any) -> subprocess.Popen[str]:
    return subprocess.Popen([*CROPTRAIL, *args], cwd=cwd, text=True, start_new_session=True, **kwargs)


def run_to_end(args: list[str], cwd: Path) -> tuple[int, str, int]:
    """(exit status, stderr, processes of its group still running 2 s after it ended)."""
    proc = start(args, cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = proc.communicate()
    return proc.returncode, out + err, reap(proc.pid, 2.0)


def wait_lock(proc: subprocess.Popen[Any], lock: Path) -> float | None:
    """Seconds until ``lock`` appeared; None when ``proc`` ended before."""
    t0 = time.perf_counter()
    while proc.poll() is None:
        if lock.exists():
            return time.perf_counter() - t0
        time.sleep(0.002)
    return None


# --------------------------------------------------------------------------------------------- the drill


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
    window: float = 0.0
    attempts: int = 0
    kills: int = 0
    group_kills: int = 0
    missed: int = 0
    intact_old: int = 0
    complete_new: int = 0
    resumed: int = 0
    lost: int = 0
    next_run_failed: int = 0
    stale_after_next: int = 0
    orphans: int = 0
    notes: list[str] = field(default_factory=list)


def drill(stage: Stage, kills: int, rng: random.Random, cwd: Path, grace: float) -> Row:
    row = Row(stage.name)
    in_place = stage.name == "train"
    lock = stage.main.with_name(f".{stage.main.name}.lock")
    proc = start(stage.args, cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t_lock = wait_lock(proc, lock)
    t_locked = time.perf_counter()
    _, err = proc.communicate()
    if proc.returncode != 0 or t_lock is None:
        raise SystemExit(f"reference run of {stage.name} failed (or took no lock {lock}):\n{err[-2000:]}")
    window = row.window = time.perf_counter() - t_locked
    reap(proc.pid, 2.0)
    before = {p: digest(p) for p, _ in stage.outputs}
    folders = sorted({p.parent for p, _ in stage.outputs} | ({stage.main} if in_place else set()))
    while row.kills < kills and row.attempts < 10 * kills:
        row.attempts += 1
        proc = start(stage.args, cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if wait_lock(proc, lock) is None:
            row.missed += 1
            row.orphans += reap(proc.pid, grace)
            continue
        locked = time.perf_counter()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=rng.uniform(0.0, 0.9 * window))  # the kill point, or earlier when the run ends
        group = row.kills % 2 == 1
        if proc.poll() is None:
            if group:
                os.killpg(proc.pid, signal.SIGKILL)  # the leader and every worker at once
            else:
                proc.kill()  # the main process only: its workers are on their own
        proc.wait()
        if proc.returncode != -signal.SIGKILL:  # it ended before the kill point: draw again, in a shorter window
            row.missed += 1
            window = max(MIN_WINDOW_S, min(window, 0.9 * (time.perf_counter() - locked)))
            row.orphans += reap(proc.pid, grace)
            continue
        row.kills += 1
        row.group_kills += group
        row.orphans += reap(proc.pid, 0.0 if group else grace)
        stale_lock = lock.exists()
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
        rc, output, left = run_to_end(args, cwd)
        row.orphans += left
        row.resumed += in_place and "resuming from" in output
        if rc != 0 or (in_place and not (stage.main / "model.json").exists()):
            row.next_run_failed += 1
            row.notes.append(output.strip().splitlines()[-1] if output.strip() else f"rc {rc}")
        if stale_lock and "took over the stale lock" not in output:
            row.notes.append("a killed run's lock was left, and the next run gave no notice of taking it over")
        stale = leftovers(folders)
        row.stale_after_next += len(stale)
        if stale:
            row.notes.append(f"stale: {stale}")
    return row


def left_running(folder: Path) -> list[str]:
    done = subprocess.run(["pgrep", "-af", str(folder)], capture_output=True, text=True)
    return [line for line in done.stdout.splitlines() if line.strip() and str(os.getpid()) != line.split()[0]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20, help="real kills per stage")
    parser.add_argument("--stages", default="extract,refine,register,train")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--grace", type=float, default=5.0, help="s a main-only kill's workers get to exit")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    began = time.perf_counter()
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
            rows.append(drill(stages[name], args.kills, rng, d, args.grace))
            print(f"{name}: {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
        running = left_running(d)
    print(f"{'stage':9} {'window s':>8} {'attempts':>8} {'kills':>5} {'group':>5} {'missed':>6} {'old kept':>8} "
          f"{'new done':>8} {'resumed':>7} {'lost':>4} {'next failed':>11} {'stale after next':>16} "
          f"{'orphans':>7}")  # fmt: skip
    for r in rows:
        resumed = f"{r.resumed:7d}" if r.stage == "train" else f"{'-':>7}"
        print(
            f"{r.stage:9} {r.window:8.2f} {r.attempts:8d} {r.kills:5d} {r.group_kills:5d} {r.missed:6d} "
            f"{r.intact_old:8d} {r.complete_new:8d} {resumed} {r.lost:4d} {r.next_run_failed:11d} "
            f"{r.stale_after_next:16d} {r.orphans:7d}"
        )
        for note in r.notes[:5]:
            print(f"    {r.stage}: {note}")
    print("window: the reference run's write phase (lock to exit); kills: real (the process was running), of them "
          "group: its whole process group; orphans: processes of a killed run's group still running "
          f"{args.grace:g} s after a main-only kill (then killed by the drill)")  # fmt: skip
    for command, n in sorted(ORPHANS.items(), key=lambda kv: -kv[1])[:6]:
        print(f"    orphans: {n} x {command}")
    print(f"processes left naming the drill's folder: {len(running)}")
    for line in running[:5]:
        print(f"    {line}")
    met = all(
        r.kills == args.kills and r.lost == 0 and r.stale_after_next == 0 and r.next_run_failed == 0 for r in rows
    )
    print(
        f"target {args.kills} real kills per stage, 0 lost outputs, 0 stale temporaries after the next run: "
        f"{'met' if met and not running else 'NOT met'} ({time.perf_counter() - began:.0f} s)"
    )


if __name__ == "__main__":
    main()
