"""The geometry conventions (docs/architecture.md): SE(3) algebra, interpolation, pinhole, paper Eq. 1, TUM."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

from data_schema import GeometryError
from data_schema.geometry import (
    compose,
    depth_to_points,
    from_tum,
    interpolate_poses,
    invert,
    make_pose,
    project,
    read_tum,
    relative_camera_motion,
    to_tum,
    transform_points,
    unproject,
    write_tum,
)

settings.register_profile("croptrail", deadline=None, max_examples=60)
settings.load_profile("croptrail")

K = np.array([[525.0, 0.0, 319.5], [0.0, 520.0, 239.5], [0.0, 0.0, 1.0]])
EPOCH_NS = 1_700_000_000_000_000_000

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
quaternions = hnp.arrays(np.float64, 4, elements=st.floats(-1.0, 1.0)).filter(lambda q: np.linalg.norm(q) > 0.1)
translations = hnp.arrays(np.float64, 3, elements=finite)
poses = st.builds(lambda q, t: make_pose(Rotation.from_quat(q), t), quaternions, translations)
points = hnp.arrays(np.float64, 3, elements=finite)


def pose_list(n: int) -> st.SearchStrategy[np.ndarray]:
    return st.lists(poses, min_size=n, max_size=n).map(np.stack)


def rot_z(angle: float) -> np.ndarray:
    return Rotation.from_euler("z", angle).as_matrix()


# ------------------------------------------------------------------------------------------- SE(3)


@given(poses)
def test_invert_round_trip(T):
    np.testing.assert_allclose(T @ invert(T), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(invert(invert(T)), T, atol=1e-9)


@given(pose_list(6))
def test_invert_is_batched(batch):
    inv = invert(batch)
    assert inv.shape == (6, 4, 4)
    for k in range(6):
        np.testing.assert_allclose(inv[k], np.linalg.inv(batch[k]), atol=1e-8)


@given(poses, poses, poses)
def test_compose_is_associative_and_is_the_matrix_product(A, B, C):
    np.testing.assert_allclose(compose(compose(A, B), C), compose(A, compose(B, C)), atol=1e-7)
    np.testing.assert_allclose(compose(A, B, C), A @ B @ C, atol=1e-7)


@given(poses, points)
def test_transform_points_matches_homogeneous_product(T, p):
    expected = (T @ np.append(p, 1.0))[:3]
    np.testing.assert_allclose(transform_points(T, p), expected, atol=1e-8)


@given(pose_list(4), hnp.arrays(np.float64, (4, 3), elements=finite))
def test_transform_points_batched_poses(batch, pts):
    out = transform_points(batch, pts)
    assert out.shape == (4, 3)
    for k in range(4):
        np.testing.assert_allclose(out[k], transform_points(batch[k], pts[k]), atol=1e-8)


def test_make_pose_layout():
    T = make_pose(rot_z(np.pi / 2), [1.0, 2.0, 3.0])
    assert T.dtype == np.float64
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(transform_points(T, [1.0, 0.0, 0.0]), [1.0, 3.0, 3.0], atol=1e-12)


# ----------------------------------------------------------------------------------- interpolation

increasing_stamps = st.lists(st.integers(0, 10**12), min_size=2, max_size=8, unique=True).map(
    lambda xs: EPOCH_NS + np.array(sorted(xs), dtype=np.int64)
)


@given(st.data())
def test_interpolation_at_knots_returns_knots_exactly(data):
    stamps = data.draw(increasing_stamps)
    T = data.draw(pose_list(len(stamps)))
    out, inside = interpolate_poses(stamps, T, stamps)
    assert inside.all()
    np.testing.assert_array_equal(out, T)  # bit-exact, not just close


@given(poses, translations, st.integers(1, 10**10))
def test_interpolation_midway_same_rotation_is_translation_midpoint(T0, t1, half_gap):
    T1 = make_pose(T0[:3, :3], t1)
    stamps = np.array([EPOCH_NS, EPOCH_NS + 2 * half_gap])
    out, inside = interpolate_poses(stamps, np.stack([T0, T1]), [EPOCH_NS + half_gap])
    assert inside.tolist() == [True]
    np.testing.assert_allclose(out[0, :3, 3], (T0[:3, 3] + t1) / 2, atol=1e-9)
    np.testing.assert_allclose(out[0, :3, :3], T0[:3, :3], atol=1e-9)


@given(st.floats(-3.0, 3.0), translations)
def test_slerp_about_z_gives_half_angle_at_midpoint(angle, t):
    T = np.stack([make_pose(np.eye(3), t), make_pose(rot_z(angle), t)])
    out, _ = interpolate_poses([0, 1_000_000], T, [500_000])
    rotvec = Rotation.from_matrix(out[0, :3, :3]).as_rotvec()
    np.testing.assert_allclose(rotvec, [0.0, 0.0, angle / 2], atol=1e-9)
    np.testing.assert_allclose(out[0, :3, 3], t, atol=1e-9)


def test_interpolation_quarter_way_is_linear_in_translation_and_angle():
    T = np.stack([make_pose(np.eye(3), [0, 0, 0]), make_pose(rot_z(1.0), [4.0, -8.0, 2.0])])
    out, _ = interpolate_poses([100, 500], T, [200])
    np.testing.assert_allclose(out[0, :3, 3], [1.0, -2.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_matrix(out[0, :3, :3]).as_rotvec(), [0, 0, 0.25], atol=1e-12)


def _three_poses():
    stamps = np.array([1000, 2000, 3000])
    T = np.stack([make_pose(rot_z(0.1 * k), [k, 0, 0]) for k in range(3)])
    return stamps, T


def test_outside_policy_error_names_the_offending_stamp():
    stamps, T = _three_poses()
    with pytest.raises(GeometryError, match=r"first offender 999 ns") as info:
        interpolate_poses(stamps, T, [1500, 999, 3001])
    assert "2 of 3 query stamps" in str(info.value)
    assert "[1000, 3000]" in str(info.value)
    with pytest.raises(GeometryError, match=r"first offender 3001 ns"):
        interpolate_poses(stamps, T, [1500, 3001])


def test_outside_policy_error_is_the_default():
    stamps, T = _three_poses()
    with pytest.raises(GeometryError):
        interpolate_poses(stamps, T, [4000])


def test_outside_policy_drop_gives_nan_and_mask():
    stamps, T = _three_poses()
    out, inside = interpolate_poses(stamps, T, [500, 1000, 2500, 3500], outside="drop")
    assert inside.tolist() == [False, True, True, False]
    assert np.isnan(out[0]).all() and np.isnan(out[3]).all()
    np.testing.assert_array_equal(out[1], T[0])
    assert np.isfinite(out[2]).all()
    np.testing.assert_allclose(out[2, :3, 3], [1.5, 0, 0])


def test_outside_policy_clamp_holds_the_end_poses():
    stamps, T = _three_poses()
    out, inside = interpolate_poses(stamps, T, [0, 2000, 10_000], outside="clamp")
    assert inside.tolist() == [False, True, False]
    np.testing.assert_array_equal(out[0], T[0])
    np.testing.assert_array_equal(out[1], T[1])
    np.testing.assert_array_equal(out[2], T[2])


@pytest.mark.parametrize("stamps", [[1000, 2000, 2000], [1000, 3000, 2000]])
def test_non_increasing_stamps_are_an_error(stamps):
    _, T = _three_poses()
    with pytest.raises(GeometryError, match=r"stamp 2 \(2000 ns\) does not follow") as info:
        interpolate_poses(stamps, T, [1500])
    assert "increase strictly" in str(info.value)


def test_interpolation_needs_matching_shapes():
    stamps, T = _three_poses()
    with pytest.raises(GeometryError, match="stamps \\[n\\] and poses \\[n, 4, 4\\]"):
        interpolate_poses(stamps[:2], T, [1500])


# ---------------------------------------------------------------------------------------- pinhole


def test_project_known_point():
    uv, z = project([0.5, -0.25, 2.0], K)
    np.testing.assert_allclose(uv, [525.0 * 0.25 + 319.5, 520.0 * -0.125 + 239.5])
    assert z == 2.0


@given(st.floats(0.0, 639.0), st.floats(0.0, 479.0), st.floats(0.05, 80.0))
def test_project_unproject_round_trip(u, v, depth):
    p = unproject([u, v], depth, K)
    assert p[2] == pytest.approx(depth)
    uv, z = project(p, K)
    np.testing.assert_allclose(uv, [u, v], atol=1e-8)
    assert z == pytest.approx(depth)


def test_points_behind_or_on_the_camera_plane_project_to_nan():
    pts = np.array([[0.1, 0.2, 1.0], [0.1, 0.2, -1.0], [0.3, 0.0, 0.0], [0.0, 0.0, -1e-9]])
    uv, z = project(pts, K)
    assert np.isfinite(uv[0]).all()
    assert np.isnan(uv[1:]).all()
    np.testing.assert_array_equal(z, pts[:, 2])


def test_depth_to_points_pixel_centres_at_integers():
    depth = np.full((4, 5), 2.0)
    Ks = np.array([[10.0, 0, 2.0], [0, 10.0, 1.0], [0, 0, 1]])
    pts = depth_to_points(depth, Ks)
    assert pts.shape == (4, 5, 3)
    np.testing.assert_allclose(pts[1, 2], [0.0, 0.0, 2.0])  # the principal point looks straight ahead
    np.testing.assert_allclose(pts[3, 4], [(4 - 2.0) / 10 * 2, (3 - 1.0) / 10 * 2, 2.0])


# --------------------------------------------------------------------------------------- paper Eq. 1


@given(poses, poses, poses, points)
def test_relative_camera_motion_maps_camera_i_to_camera_j(E, T_i, T_j, p_odom):
    T_cj_ci = relative_camera_motion(E, T_i, T_j)
    p_ci = transform_points(invert(T_i @ E), p_odom)  # odom -> base_i -> camera_i
    p_cj = transform_points(invert(T_j @ E), p_odom)
    np.testing.assert_allclose(transform_points(T_cj_ci, p_ci), p_cj, atol=1e-6)


@given(poses, poses)
def test_relative_camera_motion_to_itself_is_identity(E, T_i):
    np.testing.assert_allclose(relative_camera_motion(E, T_i, T_i), np.eye(4), atol=1e-9)


def test_relative_camera_motion_forward_drive_moves_points_closer():
    # REP-103 base (x forward) with an optical camera looking forward (z forward): driving 1 m forward
    # brings a point 5 m ahead to 4 m ahead.
    E = make_pose(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.0, 0.0, 0.5])
    T_i = np.eye(4)
    T_j = make_pose(np.eye(3), [1.0, 0.0, 0.0])
    T_cj_ci = relative_camera_motion(E, T_i, T_j)
    np.testing.assert_allclose(transform_points(T_cj_ci, [0.0, 0.0, 5.0]), [0.0, 0.0, 4.0], atol=1e-12)


def test_relative_camera_motion_is_batched():
    E = make_pose(rot_z(0.3), [0.1, 0.2, 0.3])
    T_i = np.stack([make_pose(rot_z(0.1 * k), [k, 0, 0]) for k in range(4)])
    T_j = np.stack([make_pose(rot_z(0.1 * k + 0.05), [k + 0.5, 0.1, 0]) for k in range(4)])
    batch = relative_camera_motion(E, T_i, T_j)
    assert batch.shape == (4, 4, 4)
    for k in range(4):
        np.testing.assert_allclose(batch[k], relative_camera_motion(E, T_i[k], T_j[k]), atol=1e-12)


# ------------------------------------------------------------------------------------------------ TUM


def test_to_tum_column_order_is_t_xyz_then_xyzw():
    row = to_tum([1_500_000_000], make_pose(rot_z(np.pi / 2), [1.0, 2.0, 3.0])[None])[0]
    np.testing.assert_allclose(row, [1.5, 1.0, 2.0, 3.0, 0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)], atol=1e-12)


@given(st.data())
def test_to_tum_from_tum_round_trip(data):
    stamps = data.draw(increasing_stamps)
    T = data.draw(pose_list(len(stamps)))
    back_stamps, back = from_tum(to_tum(stamps, T))
    # float64 seconds hold epoch stamps to ~0.24 us; the file path below is exact.
    assert np.abs(back_stamps - stamps).max() <= 1000
    np.testing.assert_allclose(back, T, atol=1e-9)


def test_to_tum_from_tum_exact_for_small_stamps():
    stamps = np.array([0, 33_333_333, 66_666_667, 1_000_000_001])
    T = np.stack([make_pose(rot_z(0.2 * k), [k, -k, 0.5]) for k in range(4)])
    back_stamps, _ = from_tum(to_tum(stamps, T))
    np.testing.assert_array_equal(back_stamps, stamps)


@settings(max_examples=25)
@given(st.data())
def test_write_tum_read_tum_round_trip_through_a_file(tmp_path_factory, data):
    stamps = data.draw(increasing_stamps)
    T = data.draw(pose_list(len(stamps)))
    path = tmp_path_factory.mktemp("tum") / "trajectory.txt"
    write_tum(path, stamps, T)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("#") and len(lines) == len(stamps) + 1
    assert all(len(line.split()) == 8 for line in lines[1:])
    back_stamps, back = read_tum(path)
    np.testing.assert_array_equal(back_stamps, stamps)  # stamps survive exactly
    np.testing.assert_allclose(back, T, atol=1e-7)


def test_read_tum_of_a_foreign_file(tmp_path: Path):
    path = tmp_path / "groundtruth.txt"
    path.write_text(
        "# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n"
        "1305031098.6659 1.3563 0.6305 1.6380 0.6132 0.5962 -0.3311 -0.3986\n"
    )
    stamps, T = read_tum(path)
    assert stamps.tolist() == [1_305_031_098_665_900_000]
    np.testing.assert_allclose(T[0, :3, 3], [1.3563, 0.6305, 1.6380])
    np.testing.assert_allclose(T[0, :3, :3] @ T[0, :3, :3].T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        ("", "holds no poses"),
        ("# header only\n", "holds no poses"),
        ("# t x y z qx qy qz qw\n1 2 3\n", "line 2 has 3 columns, not 8"),
        ("1 0 0 0 0 0 0 1\n2 0 0\n", "line 2 has 3 columns, not 8"),
        ("1 2 3 x 1 2 3 4\n", "could not convert string to float"),
    ],
)
def test_read_tum_bad_file_names_the_file_and_the_problem(tmp_path: Path, content: str, reason: str):
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(GeometryError) as info:
        read_tum(path)
    message = str(info.value)
    assert str(path) in message and reason in message and "t tx ty tz qx qy qz qw" in message


def test_read_tum_missing_file(tmp_path: Path):
    with pytest.raises(GeometryError, match="cannot read TUM trajectory .*missing.txt"):
        read_tum(tmp_path / "missing.txt")
