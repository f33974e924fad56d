"""Are two croptrail stores the same data? Every array (shape, dtype, values bit for bit, NaN equal to NaN) and every
attribute, except the provenance entries that name a moment or a build (``created``, ``software``) and, with
``--ignore``, keys of your choice. Used to show that a refactoring leaves the default run's outputs unchanged:

    .venv/bin/python benchmarks/compare_stores.py OLD.zarr NEW.zarr [OLD2.zarr NEW2.zarr ...]

Prints one line per store pair and exits 1 when any pair differs (the first differences are listed).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np
import zarr

#: provenance entries that differ between two runs of the same code on the same inputs
VOLATILE = ("created", "software")


def _walk(group: zarr.Group, prefix: str = "") -> dict[str, Any]:
    nodes: dict[str, Any] = {prefix or "/": group}
    for name, node in group.members():
        path = f"{prefix}/{name}"
        if isinstance(node, zarr.Group):
            nodes.update(_walk(node, path))
        else:
            nodes[path] = node
    return nodes


def _clean(attrs: dict[str, Any], ignore: set[str]) -> dict[str, Any]:
    out = {k: v for k, v in attrs.items() if k not in ignore}
    meta = out.get("croptrail")
    if isinstance(meta, dict):
        out["croptrail"] = {k: v for k, v in meta.items() if k not in VOLATILE and k not in ignore}
    return out


def differences(old: str, new: str, ignore: set[str]) -> list[str]:
    a, b = _walk(zarr.open_group(old, mode="r")), _walk(zarr.open_group(new, mode="r"))
    found = [f"only in {old}: {p}" for p in sorted(set(a) - set(b))]
    found += [f"only in {new}: {p}" for p in sorted(set(b) - set(a))]
    for path in sorted(set(a) & set(b)):
        x, y = a[path], b[path]
        if _clean(dict(x.attrs), ignore) != _clean(dict(y.attrs), ignore):
            found.append(f"{path}: attributes differ")
        if isinstance(x, zarr.Array):
            if not isinstance(y, zarr.Array) or x.shape != y.shape or x.dtype != y.dtype:
                found.append(f"{path}: shape/dtype {x.shape} {x.dtype} vs {getattr(y, 'shape', None)}")
                continue
            u, v = np.asarray(x[...]), np.asarray(y[...])
            same = np.array_equal(u, v, equal_nan=u.dtype.kind in "fc")
            if not same:
                found.append(f"{path}: values differ ({int(np.sum(u != v))} elements)")
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("stores", nargs="+", help="OLD NEW pairs")
    parser.add_argument("--ignore", action="append", default=[], help="an attribute key to leave out (repeatable)")
    args = parser.parse_args()
    if len(args.stores) % 2:
        parser.error("give stores in OLD NEW pairs")
    failed = False
    for old, new in zip(args.stores[::2], args.stores[1::2], strict=True):
        found = differences(old, new, set(args.ignore))
        verdict = "same" if not found else f"DIFFERENT ({len(found)} differences)"
        print(f"{verdict}: {old} vs {new}")
        for line in found[:20]:
            print(f"  {line}")
        failed = failed or bool(found)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
