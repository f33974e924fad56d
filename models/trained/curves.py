"""A trained folder's curves as dvclive logged them (``<folder>/dvclive/plots/metrics/**.tsv``): what the
trainer's own curves.png and evaluate's learning-curves figure plot."""

from __future__ import annotations

import csv
from pathlib import Path

#: The trained folder's dvclive directory.
DVCLIVE = "dvclive"

#: name (``train/loss``, ``val/wiou``, ``val/iou/crop``, ...) -> (dvclive steps, values)
Series = dict[str, tuple[list[float], list[float]]]


def read_series(dvclive: Path) -> Series:
    """Every metric dvclive logged under ``<dvclive>/plots/metrics`` (rows without a value left out)."""
    series: Series = {}
    root = dvclive / "plots" / "metrics"
    for tsv in sorted(root.rglob("*.tsv")):
        name = str(tsv.relative_to(root).with_suffix(""))
        with tsv.open() as handle:
            rows = list(csv.DictReader(handle, delimiter="\t"))
        key = tsv.stem
        kept = [r for r in rows if r.get(key) not in (None, "")]
        if kept:
            series[name] = ([float(r["step"]) for r in kept], [float(r[key]) for r in kept])
    return series
