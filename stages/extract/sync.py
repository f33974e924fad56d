"""Time synchronisation: depth and labels matched to colour stamps, odometry interpolated at them.

Nothing is extrapolated or guessed: a colour frame without a depth image inside the tolerance, outside
the odometry's coverage or inside an odometry gap is dropped and counted under its reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from data_schema.geometry import interpolate_poses


def match_nearest(targets: NDArray[np.int64], sources: NDArray[np.int64], tolerance_ns: int) -> NDArray[np.int64]:
    """For each target stamp the index of the nearest source stamp within the tolerance, else -1.

    ``sources`` need not be sorted; indices refer to its original order (the message order in the bag).
    """
    result = np.full(len(targets), -1, dtype=np.int64)
    if len(sources) == 0 or len(targets) == 0:
        return result
    order = np.argsort(sources, kind="stable")
    sorted_sources = sources[order]
    right = np.clip(np.searchsorted(sorted_sources, targets), 0, len(sources) - 1)
    left = np.clip(right - 1, 0, len(sources) - 1)
    pick_left = np.abs(targets - sorted_sources[left]) <= np.abs(sorted_sources[right] - targets)
    nearest = np.where(pick_left, left, right)
    close = np.abs(sorted_sources[nearest] - targets) <= tolerance_ns
    result[close] = order[nearest[close]]
    return result


@dataclass
class CleanStamps:
    """Sorted, duplicate-free stamps and the message ordinals they came from."""

    stamps: NDArray[np.int64]
    ordinals: NDArray[np.int64]
    duplicates: int
    reordered: bool


def clean_stamps(stamps: NDArray[np.int64]) -> CleanStamps:
    order = np.argsort(stamps, kind="stable")
    reordered = bool(np.any(order != np.arange(len(stamps))))
    sorted_stamps = stamps[order]
    keep = np.concatenate([[True], np.diff(sorted_stamps) > 0]) if len(stamps) else np.zeros(0, bool)
    return CleanStamps(sorted_stamps[keep], order[keep], int((~keep).sum()), reordered)


@dataclass
class FramePlan:
    """Which colour messages become frames, their depth/label messages, and the wheel pose at each."""

    stamp_ns: NDArray[np.int64]
    color_ordinal: NDArray[np.int64]
    depth_ordinal: NDArray[np.int64]
    label_ordinal: NDArray[np.int64]  # -1 = not labelled
    wheel_pose: NDArray[np.float64]
    dropped: dict[str, int] = field(default_factory=dict)
    affected_ordinal: NDArray[np.int64] | None = None  # per-pixel nuisance flags; -1 = none for this frame


def plan_frames(
    color: CleanStamps,
    depth_stamps: NDArray[np.int64],
    label_stamps: NDArray[np.int64] | None,
    odom_stamps: NDArray[np.int64],
    odom_poses: NDArray[np.float64],
    tolerance_ns: int,
    max_gap_ns: int,
    affected_stamps: NDArray[np.int64] | None = None,
) -> FramePlan:
    t = color.stamps
    depth_match = match_nearest(t, depth_stamps, tolerance_ns)
    poses, inside = interpolate_poses(odom_stamps, odom_poses, t, outside="drop")
    upper = np.clip(np.searchsorted(odom_stamps, t), 1, max(1, len(odom_stamps) - 1))
    gap = (odom_stamps[upper] - odom_stamps[upper - 1]) if len(odom_stamps) > 1 else np.zeros(len(t), np.int64)
    in_gap = inside & (gap > max_gap_ns)
    has_depth = depth_match >= 0
    keep = has_depth & inside & ~in_gap
    dropped = {
        "duplicate color stamp": color.duplicates,
        "no depth within tolerance": int((~has_depth).sum()),
        "outside odometry coverage": int((has_depth & ~inside).sum()),
        "inside an odometry gap": int((has_depth & in_gap).sum()),
    }
    labels = match_nearest(t, label_stamps, tolerance_ns) if label_stamps is not None else np.full(len(t), -1)
    affected = match_nearest(t, affected_stamps, tolerance_ns) if affected_stamps is not None else None
    return FramePlan(
        stamp_ns=t[keep],
        color_ordinal=color.ordinals[keep],
        depth_ordinal=depth_match[keep],
        label_ordinal=labels[keep],
        wheel_pose=poses[keep],
        dropped={k: v for k, v in dropped.items() if v},
        affected_ordinal=None if affected is None else affected[keep],
    )
