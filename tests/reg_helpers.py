"""Helpers of the registration tests: a poses store made from a raw store, as `croptrail refine` will write it.

Until the refine stage lands, the register tests build poses.zarr themselves from raw.zarr's wheel and
ground-truth poses (``refined`` = ground truth here: a perfect refiner), through ``create_store`` so
that it obeys the contract.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data_schema import create_store, open_store
from data_schema.provenance import EXTRACT_RUN_KEY, raw_fingerprint


def write_poses_from_raw(
    raw_path: Path,
    out: Path,
    *,
    sources: tuple[str, ...] = ("wheel", "refined", "gt"),
    record_extract_run: bool = True,
    edit: dict[str, np.ndarray] | None = None,
) -> Path:
    """poses.zarr with ``wheel`` = raw wheel_pose, ``refined`` and ``gt`` = raw gt_pose (wheel when absent).

    ``edit`` maps "recording/source" to a replacement trajectory (bad-input tests).
    """
    raw = open_store(raw_path, kind="raw")
    provenance = {EXTRACT_RUN_KEY: raw_fingerprint(raw)} if record_extract_run else {}
    with create_store(out, "poses", provenance=provenance) as writer:
        for name, g in raw.groups.items():
            group = writer.group(name, attrs={"T_base_camera": g.attrs["T_base_camera"]})
            stamps = np.asarray(g["stamp_ns"][:])
            wheel = np.asarray(g["wheel_pose"][:])
            gt = np.asarray(g["gt_pose"][:]) if "gt_pose" in g else wheel
            trajectories = {"wheel": wheel, "refined": gt, "gt": gt, "kiss_icp": wheel, "rgbd_odom": wheel}
            writer.write_array(group, "stamp_ns", stamps)
            for source in {"wheel", "refined", *sources}:  # wheel and refined are required by the contract
                trajectories_for = (edit or {}).get(f"{name}/{source}", trajectories[source])
                writer.write_array(group, source, trajectories_for)
            n = len(stamps)
            writer.write_array(group, "pair/source", np.arange(n - 1))
            writer.write_array(group, "pair/target", np.arange(1, n))
            writer.write_array(group, "pair/fitness", np.ones(n - 1))
            writer.write_array(group, "pair/rmse", np.zeros(n - 1))
            writer.write_array(group, "pair/status", np.zeros(n - 1))
    return out
