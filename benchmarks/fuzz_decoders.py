"""Fuzz extract's decoders and parsers at scale: >= 10 000 inputs per family, counting the unhandled ones.

The families (inputs and entry points) are the test suite's, ``tests/test_fuzz_decoders.py``; this script only
runs them longer, with a seed of its own, and prints per family::

    <family>: N inputs, K unhandled (ok A, refused B, s seconds)

"unhandled" is any exception that is not a CroptrailError: a croptrail bug. Each distinct one (type, message,
where raised) is printed with one failing input. Exit status 1 when any family has one.

    .venv/bin/python benchmarks/fuzz_decoders.py                      # 10 000 per family, seed 0
    .venv/bin/python benchmarks/fuzz_decoders.py --examples 500 --family rvl --seed 3
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, seed, settings

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_fuzz_decoders import FAMILIES, Family, outcome  # noqa: E402 - the tests folder joins the path first


def fuzz(family: Family, examples: int, seed_value: int) -> dict[str, Any]:
    counts = {"ok": 0, "refused": 0, "unhandled": 0}
    bugs: dict[tuple[str, str, str], Any] = {}

    @seed(seed_value)
    @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(value=family.inputs)
    def run(value: Any) -> None:
        try:
            counts[outcome(family, value)] += 1
        except Exception as exc:  # the count this script exists for: every non-CroptrailError is a bug
            counts["unhandled"] += 1
            frame = traceback.extract_tb(exc.__traceback__)[-1]
            key = (
                type(exc).__name__,
                str(exc).splitlines()[0][:160] if str(exc) else "",
                f"{frame.filename}:{frame.lineno}",
            )
            bugs.setdefault(key, value)

    started = time.perf_counter()
    run()
    return {"counts": counts, "bugs": bugs, "seconds": time.perf_counter() - started}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=10_000, help="inputs per family (default 10 000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--family", default="", help="run only the families whose name contains this")
    args = parser.parse_args()
    failed = False
    total = 0
    for family in FAMILIES:
        if args.family not in family.name:
            continue
        result = fuzz(family, args.examples, args.seed)
        c = result["counts"]
        n = c["ok"] + c["refused"] + c["unhandled"]
        total += n
        print(
            f"{family.name}: {n} inputs, {c['unhandled']} unhandled "
            f"(ok {c['ok']}, refused {c['refused']}, {result['seconds']:.0f} s)",
            flush=True,
        )
        for (kind, message, where), value in result["bugs"].items():
            failed = True
            print(f"    {kind}: {message}  [{where}]\n      input: {value!r:.400}", flush=True)
    print(f"total: {total} inputs, {'some' if failed else 0} unhandled")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
