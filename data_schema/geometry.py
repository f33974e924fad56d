"""Geometry conventions of croptrail (docs/architecture.md, Geometry conventions), in numpy.

``T_a_b`` maps coordinates in frame b to frame a (``p_a = T_a_b @ p_b``), 4x4 homogeneous, float64.
Every function accepts a single pose ``[4, 4]`` or a batch ``[..., 4, 4]``. Rotations and their
interpolation go through scipy so that quaternion conventions are never hand-rolled.
"""

from __future__ import annotations

import os
from decimal import Decimal
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from data_schema.errors import GeometryError

OutsidePolicy = Literal["error", "drop", "clamp"]


def make_pose(rotation: ArrayLike, translation: ArrayLike) -> NDArray[np.float64]:
    """A pose from a rotation (matrix ``[...,3,3]`` or scipy ``Rotation``) and a translation ``[...,3]``."""
    matrix = rotation.as_matrix() if isinstance(rotation, Rotation) else np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    batch = np.broadcast_shapes(matrix.shape[:-2], t.shape[:-1])
    pose = np.zeros((*batch, 4, 4))
    pose[..., :3, :3] = matrix
    pose[..., :3, 3] = t
    pose[..., 3, 3] = 1.0
    return pose


def invert(pose: ArrayLike) -> NDArray[np.float64]:
    """Inverse of rigid transforms, exact (transpose of the rotation), batched."""
    T = np.asarray(pose, dtype=np.float64)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(R_t, -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3]))


def nearest_rigid(pose: ArrayLike) -> tuple[NDArray[np.float64], float]:
    """The nearest proper rigid transforms (rotation by SVD, Frobenius-nearest), batched, and the largest
    ``|R R^T - I|`` entry found: real pose files (e.g. KinectFusion's printed 4x4s) carry rotations that
    are a few 1e-4 off orthonormal, and chaining or inverting them as if rigid compounds that error."""
    T = np.array(pose, dtype=np.float64)
    R = T[..., :3, :3]
    finite = np.isfinite(R).all(axis=(-2, -1))
    if not finite.any():
        return T, 0.0
    Rf = R[finite]
    error = float(np.abs(Rf @ np.swapaxes(Rf, -1, -2) - np.eye(3)).max())
    U, _, Vt = np.linalg.svd(Rf)
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    T[finite, :3, :3] = (U * D[..., None, :]) @ Vt
    return T, error


def compose(*poses: ArrayLike) -> NDArray[np.float64]:
    """``compose(A, B, C) = A @ B @ C`` (broadcast over batches)."""
    result = np.asarray(poses[0], dtype=np.float64)
    for pose in poses[1:]:
        result = result @ np.asarray(pose, dtype=np.float64)
    return result


def transform_points(pose: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Apply ``pose`` (``[4, 4]``, or a batch ``[..., 4, 4]`` broadcast against the points' batch) to points
    ``[..., 3]``."""
    T = np.asarray(pose, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if T.ndim == 2:
        return p @ T[:3, :3].T + T[:3, 3]
    moved: NDArray[np.float64] = np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]
    return moved


def relative_camera_motion(
    T_base_camera: ArrayLike, T_odom_base_i: ArrayLike, T_odom_base_j: ArrayLike
) -> NDArray[np.float64]:
    """Camera motion i -> j of paper Eq. 1: maps points of camera i into camera j.

    ``T_cj_ci = inv(T_base_camera) @ inv(T_odom_base_j) @ T_odom_base_i @ T_base_camera``.
    """
    E = np.asarray(T_base_camera, dtype=np.float64)
    return compose(invert(E), invert(T_odom_base_j), T_odom_base_i, E)


def interpolate_poses(
    stamps_ns: ArrayLike,
    poses: ArrayLike,
    query_ns: ArrayLike,
    outside: OutsidePolicy = "error",
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """SE(3) interpolation of a trajectory at query stamps: Slerp on rotation, linear on translation.

    Returns ``(poses_at_query, inside)``. Stamps outside ``[stamps[0], stamps[-1]]`` are never
    extrapolated silently: ``outside="error"`` raises, ``"drop"`` returns NaN poses there with
    ``inside`` False (the caller drops them and counts them), ``"clamp"`` holds the end pose.
    """
    t = np.asarray(stamps_ns, dtype=np.int64)
    T = np.asarray(poses, dtype=np.float64)
    q = np.asarray(query_ns, dtype=np.int64)
    if t.ndim != 1 or T.shape != (len(t), 4, 4):
        raise GeometryError(f"interpolation needs stamps [n] and poses [n, 4, 4]; got {t.shape} and {T.shape}.")
    if len(t) == 0:
        raise GeometryError("interpolation needs at least one pose; the trajectory is empty.")
    if np.any(np.diff(t) <= 0):
        bad = int(np.argmax(np.diff(t) <= 0))
        raise GeometryError(
            f"pose stamps must increase strictly; stamp {bad + 1} ({t[bad + 1]} ns) does not follow {t[bad]} ns. "
            "Sort the trajectory and remove duplicate stamps first."
        )
    inside = (q >= t[0]) & (q <= t[-1])
    if outside == "error" and not inside.all():
        n_out = int((~inside).sum())
        raise GeometryError(
            f"{n_out} of {len(q)} query stamps lie outside the pose coverage [{t[0]}, {t[-1]}] ns "
            f"(first offender {q[~inside][0]} ns). Drop those frames (policy 'drop') or supply poses that cover them."
        )
    qc = np.clip(q, t[0], t[-1])
    if len(t) == 1:
        out = np.broadcast_to(T[0], (len(q), 4, 4)).copy()
    else:
        # Work in float seconds relative to the first stamp: int64 ns would lose precision in float64.
        rel = (t - t[0]).astype(np.float64) * 1e-9
        relq = (qc - t[0]).astype(np.float64) * 1e-9
        rotations = Slerp(rel, Rotation.from_matrix(T[:, :3, :3]))(relq)
        translation = np.stack([np.interp(relq, rel, T[:, k, 3]) for k in range(3)], axis=-1)
        out = make_pose(rotations.as_matrix(), translation)
        exact = np.searchsorted(t, qc)
        hit = (exact < len(t)) & (t[np.minimum(exact, len(t) - 1)] == qc)
        out[hit] = T[exact[hit]]  # knots come back bit-exact
    if outside == "drop":
        out[~inside] = np.nan
    return out, inside


# ------------------------------------------------------------------------------------------- pinhole


def project(points_cam: ArrayLike, K: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pinhole projection ``u = fx X/Z + cx, v = fy Y/Z + cy``; returns ``(uv [...,2], z [...])``.

    Points with ``Z <= 0`` get NaN pixel coordinates: they are behind the camera.
    """
    p = np.asarray(points_cam, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * p[..., 0] / z + K[0, 2]
        v = K[1, 1] * p[..., 1] / z + K[1, 2]
    uv = np.stack([u, v], axis=-1)
    uv[z <= 0] = np.nan
    return uv, z


def unproject(uv: ArrayLike, depth: ArrayLike, K: ArrayLike) -> NDArray[np.float64]:
    """Back-project pixels ``[...,2]`` with depth (metres, along the optical axis) to camera points."""
    uv = np.asarray(uv, dtype=np.float64)
    d = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0] * d
    y = (uv[..., 1] - K[1, 2]) / K[1, 1] * d
    return np.stack([x, y, d], axis=-1)


def depth_to_points(depth_m: ArrayLike, K: ArrayLike) -> NDArray[np.float64]:
    """Camera points ``[H, W, 3]`` of a depth image in metres (pixel centres at integer coordinates)."""
    d = np.asarray(depth_m, dtype=np.float64)
    v, u = np.mgrid[0 : d.shape[0], 0 : d.shape[1]]
    return unproject(np.stack([u, v], axis=-1), d, K)


# ----------------------------------------------------------------------------------------------- TUM


def to_tum(stamps_ns: ArrayLike, poses: ArrayLike) -> NDArray[np.float64]:
    """Rows ``timestamp_s tx ty tz qx qy qz qw`` of the TUM trajectory format (scipy's xyzw order)."""
    T = np.asarray(poses, dtype=np.float64)
    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    seconds = np.asarray(stamps_ns, dtype=np.int64) / 1e9
    return np.column_stack([seconds, T[:, :3, 3], quat])


def from_tum(rows: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Stamps (ns) and poses from TUM rows; quaternions are normalised by scipy."""
    r = np.atleast_2d(np.asarray(rows, dtype=np.float64))
    if r.shape[1] != 8:
        raise GeometryError(f"TUM rows have 8 columns (t tx ty tz qx qy qz qw); got {r.shape[1]}.")
    stamps = np.round(r[:, 0] * 1e9).astype(np.int64)
    return stamps, make_pose(Rotation.from_quat(r[:, 4:8]).as_matrix(), r[:, 1:4])


def write_tum(path: str | os.PathLike[str], stamps_ns: ArrayLike, poses: ArrayLike) -> None:
    """A TUM file; stamps are written exactly (``seconds.nanoseconds`` from the integer ns, not via float64,
    which holds epoch seconds only to ~0.2 us), so :func:`read_tum` gives the very same stamps back."""
    rows = to_tum(stamps_ns, poses)
    ns = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for stamp, row in zip(ns.tolist(), rows, strict=True):
            sign, (sec, frac) = "-" if stamp < 0 else "", divmod(abs(stamp), 1_000_000_000)
            f.write(f"{sign}{sec}.{frac:09d} " + " ".join(f"{v:.9f}" for v in row[1:]) + "\n")


def read_tum(path: str | os.PathLike[str]) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Stamps (ns, parsed exactly from the decimal text) and poses of a TUM trajectory file."""
    try:
        with open(path) as f:
            lines = [
                (n, line.split()) for n, line in enumerate(f, 1) if line.strip() and not line.lstrip().startswith("#")
            ]
        if not lines:
            raise ValueError("the file holds no poses")
        for n, cols in lines:
            if len(cols) != 8:
                raise ValueError(f"line {n} has {len(cols)} columns, not 8")
        fields = [cols for _, cols in lines]
        rows = np.array(fields, dtype=np.float64)  # non-numeric fields: ValueError
        stamps = np.array([int((Decimal(r[0]) * 1_000_000_000).to_integral_value()) for r in fields], dtype=np.int64)
    except (OSError, ValueError, ArithmeticError) as exc:
        raise GeometryError(
            f"cannot read TUM trajectory {path}: {exc}. Each line must be 't tx ty tz qx qy qz qw'."
        ) from None
    _, poses = from_tum(rows)
    return stamps, poses
