"""Per-recording work on a dask cluster with every store on S3: ``croptrail extract``, ``refine``
and ``register`` with ``--scheduler`` on a cluster of separate worker processes, the stores on the moto S3 server.
The workers write their recordings' groups into the store's temporary prefix by URL; the command commits the one
merged store. The results equal a local run's."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from data_schema.store import open_store

pytestmark = pytest.mark.remote

BIN = Path(sys.executable).parent


def _croptrail(args: list[str], cwd: Path) -> None:
    done = subprocess.run(
        [str(BIN / "croptrail"), *args],
        cwd=cwd,
        env={**os.environ, "COLUMNS": "120"},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]


def _arrays(url: str) -> dict[str, np.ndarray]:
    store = open_store(url)
    return {
        f"{name}/{spec.path}": np.asarray(group[spec.path][...])
        for name, group in store.groups.items()
        for spec in store.spec.arrays
        if spec.path in group
    }


@pytest.fixture
def cluster(s3_bucket: str):
    """Worker processes started with the test's S3 variables in their environment (as the recipe's workers are)."""
    import distributed

    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, worker_class=distributed.Nanny
    ) as local:
        yield local


def test_extract_refine_register_on_a_dask_cluster_with_stores_on_s3(s3_bucket: str, cluster, tmp_path: Path) -> None:
    _croptrail(
        ["simulate", "--recordings", "2", "--duration", "0.6", "--width", "96", "--height", "64", "--out", "bags"],
        tmp_path,
    )
    (tmp_path / "params.yaml").write_text(
        "sequences:\n  splits:\n    by: recording\n    counts: {train: rest}\n"  # 2 recordings: all train
    )
    remote, local = f"{s3_bucket}/season", str(tmp_path / "local")
    address = ["--scheduler", cluster.scheduler_address]
    for base, extra in ((remote, address), (local, ["--workers", "1"])):
        _croptrail(["extract", "bags", "--out", f"{base}/raw.zarr", *extra], tmp_path)
        _croptrail(
            ["refine", "--raw", f"{base}/raw.zarr", "--out", f"{base}/poses.zarr", "--report", f"rep-{len(extra)}"]
            + extra,
            tmp_path,
        )
        _croptrail(["sequences", "--raw", f"{base}/raw.zarr", "--out", f"{base}/sequences.zarr"], tmp_path)
        _croptrail(
            [
                "register",
                "--raw",
                f"{base}/raw.zarr",
                "--poses",
                f"{base}/poses.zarr",
                "--sequences",
                f"{base}/sequences.zarr",
                "--out",
                f"{base}/registration.zarr",
                "--sources",
                "wheel,refined",
                *extra,
            ],
            tmp_path,
        )
    for store in ("raw.zarr", "sequences.zarr", "registration.zarr"):
        got, expected = _arrays(f"{remote}/{store}"), _arrays(f"{local}/{store}")
        assert sorted(got) == sorted(expected), store
        for key in expected:
            np.testing.assert_array_equal(got[key], expected[key], err_msg=f"{store}/{key}")
    got, expected = _arrays(f"{remote}/poses.zarr"), _arrays(f"{local}/poses.zarr")
    assert sorted(got) == sorted(expected)
    for key in expected:
        np.testing.assert_allclose(got[key], expected[key], atol=1e-6, err_msg=key)
    assert len(open_store(f"{remote}/raw.zarr").groups) == 2  # the workers' recordings merged into one store
