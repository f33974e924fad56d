"""Ctrl-C drill: SIGINT to the whole process group (as a terminal's Ctrl-C) at random moments of
``croptrail extract``'s write phase over an existing raw.zarr, then count what is left beside it.

Each try starts extract, waits for its output lock (the write has begun), sleeps a uniform random part of the
reference run's write time and sends SIGINT to the group. Counted: exit status 130, exactly one ``interrupted`` line
on stderr, hidden left-overs beside the store (``.raw.zarr.tmp-*``, markers, lock, ``.old-``), the store unchanged.

    .venv/bin/python benchmarks/drill_sigint.py [--tries 20] [--seed 0] [--sigterm]

Target: 0 temporaries left after 20 tries.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run as a script: its sibling drill_kill
from drill_kill import digest, leftovers  # noqa: E402  # after the path it is found on

CROPTRAIL = [str(Path(sys.executable).with_name("croptrail"))]  # the entry point, as a user runs it


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tries", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sigterm", action="store_true", help="send SIGTERM to the main process instead")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    sig, code = (signal.SIGTERM, 143) if args.sigterm else (signal.SIGINT, 130)
    with tempfile.TemporaryDirectory(prefix="drill-sigint-") as tmp:
        d = Path(tmp)
        sim = ["simulate", "--recordings", "2", "--duration", "3", "--width", "64", "--height", "64", "--out", "bags"]
        subprocess.run([*CROPTRAIL, *sim], cwd=d, check=True, capture_output=True)
        extract = [*CROPTRAIL, "extract", "bags", "--out", "raw.zarr"]
        lock = d / ".raw.zarr.lock"
        t0 = time.perf_counter()
        ref = subprocess.Popen(extract, cwd=d, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        while ref.poll() is None and not lock.exists():
            time.sleep(0.002)
        t_lock = time.perf_counter() - t0
        ref.wait()
        window = time.perf_counter() - t0 - t_lock
        before = digest(d / "raw.zarr")
        hit = left = exit_ok = one_line = unchanged = 0
        notes = []
        for _ in range(args.tries):
            proc = subprocess.Popen(
                extract, cwd=d, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True
            )
            while proc.poll() is None and not lock.exists():
                time.sleep(0.002)
            time.sleep(rng.uniform(0.0, window))
            if proc.poll() is None:
                if args.sigterm:
                    os.kill(proc.pid, sig)
                else:
                    os.killpg(proc.pid, sig)
            _, stderr = proc.communicate()
            if proc.returncode == 0:
                continue  # finished before the signal
            hit += 1
            exit_ok += proc.returncode == code
            lines = [line for line in stderr.splitlines() if line.startswith("interrupted")]
            one_line += len(lines) == 1
            time.sleep(0.5)  # let stopped workers go
            stale = leftovers([d])
            left += len(stale)
            unchanged += digest(d / "raw.zarr") == before
            if proc.returncode != code or len(lines) != 1 or stale:
                notes.append(f"rc {proc.returncode}, lines {lines}, left {stale}, tail {stderr.strip()[-300:]!r}")
    name = signal.Signals(sig).name
    print(f"{name} during extract's write: {args.tries} tries, {hit} interrupted a running write")
    print(f"  exit {code}: {exit_ok}/{hit}   one 'interrupted' line: {one_line}/{hit}")
    print(f"  store unchanged: {unchanged}/{hit}")
    print(f"  temporaries / markers / locks left: {left}")
    for note in notes[:5]:
        print(f"  {note}")
    print(f"target 0 temporaries left: {'met' if left == 0 else 'NOT met'}")


if __name__ == "__main__":
    main()
