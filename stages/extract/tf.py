"""Static transform chains from /tf_static (and /tf) messages, e.g. base_link -> camera optical frame."""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from data_schema.geometry import invert, make_pose
from stages.extract.errors import ExtractError

#: A quaternion shorter than this has no direction: not a rotation, whatever its normalisation.
MIN_QUATERNION_NORM = 1e-6


def transform_to_matrix(transform: Any, what: str = "a transform") -> NDArray[np.float64]:
    """geometry_msgs/Transform -> 4x4 T_parent_child; ExtractError when it holds no usable rigid motion.

    ``what`` names the transform in the error (e.g. "/tf_static base_link -> camera_link").
    """
    t, q = transform.translation, transform.rotation
    translation = np.array([t.x, t.y, t.z], dtype=np.float64)
    quaternion = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    unit = unit_quaternion(quaternion)
    if not np.isfinite(translation).all() or unit is None:
        raise ExtractError(
            f"{what} holds no usable rigid motion (translation {translation.tolist()}, quaternion xyzw "
            f"{quaternion.tolist()}): values must be finite and the quaternion non-zero. Fix the publisher, or "
            "give the extrinsics in params (extract.T_base_camera) and leave this topic out (extract.topics)."
        )
    return make_pose(Rotation.from_quat(unit).as_matrix(), translation)


def unit_quaternion(q: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """``q`` (xyzw, or rows of them) normalised, or None when one is not finite or is shorter than
    :data:`MIN_QUATERNION_NORM`. Scaled by its largest entry first, so that 1e300 does not overflow to inf."""
    q = np.asarray(q, dtype=np.float64)
    if not np.isfinite(q).all():
        return None
    scale = np.abs(q).max(axis=-1, keepdims=True)
    if not (scale > 0).all():
        return None
    with np.errstate(under="ignore"):
        direction = q / scale
        norm = np.linalg.norm(direction, axis=-1, keepdims=True) * scale
    if not (norm >= MIN_QUATERNION_NORM).all():
        return None
    unit: NDArray[np.float64] = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    return unit


class TransformTree:
    """Edges parent -> child with T_parent_child; lookups walk the tree in either direction."""

    def __init__(self) -> None:
        self.edges: dict[tuple[str, str], NDArray[np.float64]] = {}

    def add(self, stamped: Any, topic: str = "/tf_static") -> None:
        parent = str(stamped.header.frame_id).lstrip("/")
        child = str(stamped.child_frame_id).lstrip("/")
        self.edges[(parent, child)] = transform_to_matrix(stamped.transform, f"{topic} {parent} -> {child}")

    @property
    def frames(self) -> set[str]:
        return {f for edge in self.edges for f in edge}

    def lookup(self, target: str, source: str) -> NDArray[np.float64] | None:
        """T_target_source, or None when the two frames are not connected."""
        target, source = target.lstrip("/"), source.lstrip("/")
        neighbours: dict[str, list[tuple[str, NDArray[np.float64]]]] = {}
        for (parent, child), T in self.edges.items():
            neighbours.setdefault(parent, []).append((child, T))
            neighbours.setdefault(child, []).append((parent, invert(T)))
        best: dict[str, NDArray[np.float64]] = {target: np.eye(4)}
        queue = deque([target])
        while queue:
            frame = queue.popleft()
            if frame == source:
                return best[frame]
            for other, T_frame_other in neighbours.get(frame, []):
                if other not in best:
                    best[other] = best[frame] @ T_frame_other
                    queue.append(other)
        return None
