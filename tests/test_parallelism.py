"""Same inputs, same outputs, whatever the parallelism: the tiny pipeline run with --workers 1 and --workers 2.

extract and register write the same array bytes and attributes for 1 or 2 workers (and sequences twice over);
refine's decisions (pairs, statuses, flags) are identical and its poses agree to a stated tolerance: Open3D's tensor
RGB-D odometry is not bit-reproducible even on one thread (docs/measured.md), so refine is the one stage promised a
tolerance rather than bytes. Each run works in its own folder with the same relative paths, as DVC runs stages.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner

from pipeline.cli import app

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from compare_stores import differences  # noqa: E402  # a benchmark script's function, found on its path

#: refine's promise across worker counts (and runs): refined poses within this many metres of each other
POSE_TOLERANCE_M = 1e-4


@contextmanager
def _inside(folder: Path) -> Iterator[None]:
    folder.mkdir(exist_ok=True)
    before = os.getcwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(before)


def _croptrail(folder: Path, *args: str) -> None:
    with _inside(folder):
        result = CliRunner().invoke(app, list(args))
    assert result.exit_code == 0, result.output


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("parallel")
    (root / "params.yaml").write_text(
        "simulate: {recordings: 3, duration: 1.5, width: 96, height: 64, label_every: 3}\n"
        "sequences: {length: 3, splits: {by: recording, counts: {train: rest, val: 1, eval: 1}}}\n"
        "refine: {kiss_icp: {enabled: false}}\n"
    )
    _croptrail(root, "simulate", "--params", "params.yaml", "--out", "bags")
    for workers in (1, 2):
        run = root / f"w{workers}"
        _croptrail(run, "extract", "../bags", "--out", "raw.zarr", "--workers", str(workers))
        _croptrail(run, "sequences", "--raw", "raw.zarr", "--out", "sequences.zarr", "--params", "../params.yaml")
        _croptrail(run, "refine", "--raw", "raw.zarr", "--out", "poses.zarr", "--params", "../params.yaml",
                   "--workers", str(workers))  # fmt: skip
    return root


@pytest.mark.slow
def test_extract_and_sequences_write_the_same_bytes_with_one_or_two_workers(tiny: Path) -> None:
    for store in ("raw.zarr", "sequences.zarr"):
        assert differences(str(tiny / "w1" / store), str(tiny / "w2" / store), set()) == [], store


@pytest.mark.slow
def test_register_writes_the_same_bytes_with_one_or_two_workers_from_the_same_poses(tiny: Path) -> None:
    for workers in (1, 2):
        run = tiny / f"reg{workers}"
        _croptrail(run, "register", "--raw", "../w1/raw.zarr", "--poses", "../w1/poses.zarr", "--sequences",
                   "../w1/sequences.zarr", "--out", "registration.zarr", "--params", "../params.yaml",
                   "--workers", str(workers))  # fmt: skip
    assert differences(str(tiny / "reg1/registration.zarr"), str(tiny / "reg2/registration.zarr"), set()) == []


def test_refine_decides_the_same_and_its_poses_agree_within_the_tolerance(tiny: Path) -> None:
    one, two = (zarr.open_group(str(tiny / f"w{w}" / "poses.zarr"), mode="r") for w in (1, 2))
    names = sorted(one.group_keys())
    assert names == sorted(two.group_keys()) and names
    for name in names:
        a, b = one[name], two[name]
        for decision in ("pair/source", "pair/target", "pair/status", "pair/flags"):
            np.testing.assert_array_equal(np.asarray(a[decision]), np.asarray(b[decision]), err_msg=decision)
        refined_a, refined_b = np.asarray(a["refined"]), np.asarray(b["refined"])
        finite = np.isfinite(refined_a)
        np.testing.assert_array_equal(finite, np.isfinite(refined_b))
        assert np.abs(refined_a[finite] - refined_b[finite]).max() < POSE_TOLERANCE_M
