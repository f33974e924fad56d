"""kiss-icp over one recording, run as ``python -m stages.refine.kiss_worker JOB.json OUT.npz``.

It runs in a process of its own because kiss-icp's C++ core aborts the whole process (SOPHUS_ENSURE,
exit 134) on inputs it dislikes, which Python cannot catch. It writes ``OUT.npz`` with the poses
``T_c0_ck`` (camera 0 <- camera k) of every frame only when it finishes; progress goes to stderr as
``frame <k>`` lines so that the parent can say how far it got before an abort.
"""

from __future__ import annotations

import json
import sys

import numpy as np

BLOCK = 32


def main(job_path: str, out_path: str) -> int:
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    from data_schema.store import array_at, open_group_read, read

    with open(job_path) as file:
        job = json.loads(file.read())
    K = np.asarray(job["K"], dtype=np.float64)
    config = KISSConfig()
    config.data.max_range = job["max_range"]
    config.data.min_range = job["min_range"]
    config.data.deskew = job["deskew"]
    config.mapping.voxel_size = job["voxel_size"]
    config.adaptive_threshold.initial_threshold = job["initial_threshold"]
    config.adaptive_threshold.min_motion_th = job["min_motion_th"]
    config.registration.max_num_threads = job.get("threads", 1)
    odometry = KissICP(config)
    depth = array_at(open_group_read(job["raw"]), f"{job['recording']}/depth")
    s = job["stride"]
    n = depth.shape[0]
    v, u = np.mgrid[0 : depth.shape[1] : s, 0 : depth.shape[2] : s]
    poses = np.empty((n, 4, 4))
    # kiss-icp predicts the next pose as last_pose @ last_delta (constant velocity); the wheel prior's camera
    # motion is a far better prediction on a robot, so it replaces last_delta before each frame
    deltas = np.asarray(job["prior_deltas"], dtype=np.float64) if job.get("prior_deltas") else None
    for lo in range(0, n, BLOCK):
        block = read(depth, (slice(lo, min(n, lo + BLOCK)), slice(None, None, s), slice(None, None, s)))
        for k, d_mm in enumerate(block):
            z = d_mm.astype(np.float64) * 1e-3
            keep = (z >= job["depth_min"]) & (z <= job["depth_trunc"])
            x = (u[keep] - K[0, 2]) / K[0, 0] * z[keep]
            y = (v[keep] - K[1, 2]) / K[1, 1] * z[keep]
            points = np.stack([x, y, z[keep]], axis=-1)
            frame = lo + k
            if deltas is not None and frame > 0 and np.isfinite(deltas[frame - 1]).all():
                odometry.last_delta = deltas[frame - 1]
            odometry.register_frame(np.ascontiguousarray(points), np.zeros(len(points)))
            poses[lo + k] = odometry.last_pose
            print(f"frame {lo + k}", file=sys.stderr, flush=True)
    np.savez(out_path, poses=poses)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
