"""The registration layer (models/registration.py) against brute-force references, real frames and the simulator.

Every expected value comes from plain per-pixel Python loops written from the paper's equations
(``ref_*`` below), from numpy geometry of data_schema, or from the simulator's own frames, never from
the code under test.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
import zarr
from scipy.spatial.transform import Rotation

from data_schema.geometry import depth_to_points, invert, make_pose, project, transform_points
from models.registration import (
    EMPTY_FILL,
    FeatureWarp,
    RegistrationError,
    ShiftField,
    check_rigid,
    compute_shift,
    relative_camera_motion,
    resize_shift,
    splat_index,
    warp,
)

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
TUM = REAL / "tum_single_frame"
TUM_K = np.array([[535.4, 0.0, 320.1], [0.0, 539.2, 247.6], [0.0, 0.0, 1.0]])
K_SMALL = np.array([[20.0, 0.0, 7.5], [0.0, 20.0, 5.5], [0.0, 0.0, 1.0]])  # 16 x 12 images


# ------------------------------------------------------------------------------------ references


def ref_shift(depth: np.ndarray, T: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Paper Eq. 2 pixel by pixel: back-project, transform, project; invalid -> NaN / 0."""
    H, W = depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    shift = np.full((H, W, 2), np.nan)
    z = np.zeros((H, W))
    static = np.abs(T - np.eye(4)).max() <= 1e-9
    for v in range(H):
        for u in range(W):
            d = float(depth[v, u])
            if static:
                shift[v, u] = (0.0, 0.0)
                z[v, u] = d if d > 0 else 0.0
                continue
            if not d > 0 or not math.isfinite(d):
                continue
            p = [(u - cx) / fx * d, (v - cy) / fy * d, d]
            q = [sum(T[r][c] * p[c] for c in range(3)) + T[r][3] for r in range(3)]
            if q[2] <= 0:
                continue
            uj, vj = fx * q[0] / q[2] + cx, fy * q[1] / q[2] + cy
            if not (-0.5 < uj < W - 0.5 and -0.5 < vj < H - 0.5):
                continue
            shift[v, u] = (uj - u, vj - v)
            z[v, u] = q[2]
    return shift, z


def ref_resize(shift: np.ndarray, z: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 4 cell by cell: bilinear (align_corners=False, torch's tap rule) over valid taps only, then scaled."""
    H, W = z.shape
    if (h, w) == (H, W):
        return shift.copy(), z.copy()
    out = np.full((h, w, 2), np.nan)
    zout = np.zeros((h, w))

    def taps(i: int, n_in: int, n_out: int) -> list[tuple[int, float]]:
        src = max((i + 0.5) * n_in / n_out - 0.5, 0.0)
        i0 = int(math.floor(src))
        i1 = i0 + 1 if i0 < n_in - 1 else i0
        lam = src - i0
        return [(i0, 1.0 - lam), (i1, lam)]

    for i in range(h):
        for j in range(w):
            acc, wsum, zacc, zw = [0.0, 0.0], 0.0, 0.0, 0.0
            for y, wy in taps(i, H, h):
                for x, wx in taps(j, W, w):
                    weight = wy * wx
                    if weight > 0 and not np.isnan(shift[y, x, 0]):
                        acc[0] += weight * shift[y, x, 0]
                        acc[1] += weight * shift[y, x, 1]
                        wsum += weight
                        if z[y, x] > 0:
                            zacc += weight * z[y, x]
                            zw += weight
            if wsum > 0:
                out[i, j] = (acc[0] / wsum * w / W, acc[1] / wsum * h / H)
                if zw > 0:
                    zout[i, j] = zacc / zw
    return out, zout


def ref_warp(
    features: np.ndarray, shift: np.ndarray, z: np.ndarray, rounding: str = "round", fill: float = EMPTY_FILL
) -> np.ndarray:
    """Forward splat cell by cell at the features' size; nearest z_j wins, ties -> smallest source index.

    Positions are computed in float32 like the layer (x = u + du, then floor(x + 0.5)), so that the
    same Δ gives the same cells; unknown z (0) ranks behind every known one.
    """
    C, h, w = features.shape
    best: dict[tuple[int, int], tuple[float, int]] = {}
    for v in range(h):
        for u in range(w):
            du, dv = np.float32(shift[v, u, 0]), np.float32(shift[v, u, 1])
            if np.isnan(du) or np.isnan(dv):
                continue
            x, y = np.float32(u) + du, np.float32(v) + dv
            if rounding == "round":
                cx, cy = math.floor(np.float32(x + np.float32(0.5))), math.floor(np.float32(y + np.float32(0.5)))
            else:
                cx, cy = math.trunc(float(x)), math.trunc(float(y))
            if not (0 <= cx < w and 0 <= cy < h):
                continue
            zz = float(np.float32(z[v, u])) if z[v, u] > 0 else math.inf
            candidate = (zz, v * w + u)
            if (cy, cx) not in best or candidate < best[(cy, cx)]:
                best[(cy, cx)] = candidate
    out = np.full((C, h, w), fill, dtype=features.dtype)
    for (cy, cx), (_, k) in best.items():
        out[:, cy, cx] = features[:, k // w, k % w]
    return out


# ----------------------------------------------------------------------------------------- scenes


def random_pose(rng: np.random.Generator, angle: float = 0.15, shift: float = 0.3) -> np.ndarray:
    return make_pose(Rotation.from_rotvec(rng.normal(size=3) * angle), rng.normal(size=3) * shift)


def occluding_scene(rng: np.random.Generator, H: int = 12, W: int = 16) -> np.ndarray:
    """A tilted background with bumps, a near box in front of it (occluder), and holes."""
    v, u = np.mgrid[0:H, 0:W]
    depth = 2.0 + 0.05 * u - 0.03 * v + 0.1 * rng.random((H, W))
    y0, x0 = rng.integers(1, H // 2), rng.integers(1, W // 2)
    depth[y0 : y0 + H // 3, x0 : x0 + W // 3] = 0.8 + 0.02 * rng.random()
    depth[rng.random((H, W)) < 0.1] = 0.0  # holes
    depth[0, 0] = np.nan  # a NaN reading is a hole too
    return depth


def t64(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))


# ------------------------------------------------------------------------------------------ shift Δ


@pytest.mark.parametrize("seed", range(4))
def test_shift_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    depth = occluding_scene(rng)
    T = random_pose(rng) if seed else make_pose(np.eye(3), [0.4, 0.0, 0.0])  # seed 0: a sideways move, parallax
    if seed == 3:
        T = make_pose(Rotation.from_rotvec([0.0, 2.5, 0.0]), [0.0, 0.0, 0.5])  # most points land behind camera j
    expected, z_expected = ref_shift(depth, T, K_SMALL)
    shift, z = compute_shift(t64(depth)[None], t64(T)[None], t64(K_SMALL))
    got, zgot = shift[0].numpy(), z[0].numpy()
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    np.testing.assert_allclose(got, expected, atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(zgot, z_expected, atol=1e-12)
    assert np.isnan(got[0, 0]).all()  # the NaN reading
    # the same scene in float32 (the default) agrees to well below the cache's step
    shift32, z32 = compute_shift(torch.from_numpy(depth.astype(np.float32))[None], t64(T)[None], t64(K_SMALL))
    both = ~np.isnan(expected[..., 0]) & ~np.isnan(shift32[0, ..., 0].numpy())
    assert (np.isnan(shift32[0, ..., 0].numpy()) != np.isnan(expected[..., 0])).mean() < 0.02  # only at image borders
    np.testing.assert_allclose(shift32[0].numpy()[both], expected[both], atol=2e-4)
    np.testing.assert_allclose(z32[0].numpy()[both], z_expected[both], rtol=1e-6)


def test_shift_is_batched_with_per_item_intrinsics():
    rng = np.random.default_rng(7)
    depths = np.stack([occluding_scene(rng) for _ in range(3)])
    poses = np.stack([random_pose(rng) for _ in range(3)])
    Ks = np.stack([K_SMALL, K_SMALL * [[1.1], [1.1], [1]], K_SMALL * [[0.9], [1.0], [1]]])
    shift, z = compute_shift(t64(depths), t64(poses), t64(Ks))
    for b in range(3):
        expected, z_expected = ref_shift(depths[b], poses[b], Ks[b])
        np.testing.assert_allclose(shift[b].numpy(), expected, atol=1e-9, equal_nan=True)
        np.testing.assert_allclose(z[b].numpy(), z_expected, atol=1e-12)


def test_relative_camera_motion_is_paper_eq1():
    rng = np.random.default_rng(3)
    E, Ti, Tj = random_pose(rng), random_pose(rng, shift=5.0), random_pose(rng, shift=5.0)
    expected = invert(E) @ invert(Tj) @ Ti @ E
    np.testing.assert_allclose(relative_camera_motion(t64(E), t64(Ti), t64(Tj)).numpy(), expected, atol=1e-12)
    np.testing.assert_allclose(relative_camera_motion(t64(E), t64(Ti), t64(Ti)).numpy(), np.eye(4), atol=1e-12)


# ------------------------------------------------------------------------------------------------ warp


def collision_field(
    rng: np.random.Generator, h: int, w: int, fraction_invalid: float = 0.15
) -> tuple[np.ndarray, np.ndarray]:
    """Shifts drawn to make many sources land in one cell; z from a few levels, so exact z ties happen."""
    shift = rng.normal(scale=2.0, size=(h, w, 2))
    shift[rng.random((h, w)) < fraction_invalid] = np.nan
    z = rng.choice([0.5, 1.0, 1.5, 2.0], size=(h, w))
    z[np.isnan(shift[..., 0])] = 0.0
    z[rng.random((h, w)) < 0.05] = 0.0  # valid shift, unknown depth (as in a static pair): ranks last
    return shift, z


@pytest.mark.parametrize("rounding", ["round", "trunc"])
@pytest.mark.parametrize("seed", range(3))
def test_warp_matches_brute_force_with_collisions(seed, rounding):
    rng = np.random.default_rng(seed)
    h, w = 9, 13
    shift, z = collision_field(rng, h, w)
    features = rng.normal(size=(2, 3, h, w)).astype(np.float32)
    shift_t = torch.from_numpy(np.stack([shift, shift[::-1, ::-1]]).astype(np.float32))
    z_t = torch.from_numpy(np.stack([z, z[::-1, ::-1]]).astype(np.float32))
    got = warp(torch.from_numpy(features), shift_t, z_t, rounding=rounding).numpy()
    for b in range(2):
        expected = ref_warp(features[b], shift_t[b].numpy(), z_t[b].numpy(), rounding)
        np.testing.assert_array_equal(got[b], expected)
    # the data really has collisions and ties, so the z-buffer and the tie-break are exercised
    winner, hit = splat_index(shift_t, z_t, rounding)
    assert int(hit.sum()) < int(torch.isfinite(shift_t[..., 0]).sum())


def test_occluder_wins_over_background_and_matches_reference():
    rng = np.random.default_rng(11)
    depth = occluding_scene(rng)
    T = make_pose(np.eye(3), [0.35, 0.0, 0.0])  # the near box moves 4x further in the image than the wall
    shift, z = compute_shift(torch.from_numpy(depth.astype(np.float32))[None], t64(T)[None], t64(K_SMALL))
    features = np.stack([depth.astype(np.float32), rng.normal(size=depth.shape).astype(np.float32)])
    got = warp(torch.from_numpy(features)[None], shift, z)[0].numpy()
    np.testing.assert_array_equal(got, ref_warp(features, shift[0].numpy(), z[0].numpy()))
    near = got[0] < 1.0
    assert near.sum() >= (depth < 1.0).sum() * 0.5  # the box is there, on top of the wall


def test_warp_with_resize_matches_brute_force_exactly():
    """Δ built of dyadic values, constant on 2x2 blocks, z from dyadic levels: every step is exact in
    float32, so the layer (torch bilinear + normalisation + Eq. 4 + z-buffer) must match the loops bit for bit."""
    rng = np.random.default_rng(5)
    h, w = 8, 10
    low = rng.integers(-12, 12, size=(h, w, 2)) + rng.choice(
        [0.0, 0.125, 0.25, 0.375, 0.625, 0.75, 0.875], size=(h, w, 2)
    )
    full = np.repeat(np.repeat(2 * low, 2, axis=0), 2, axis=1)  # Eq. 4 halves it again
    z_full = np.repeat(np.repeat(rng.choice([0.5, 1.25, 1.5, 2.0], size=(h, w)), 2, axis=0), 2, axis=1)
    holes = rng.random(full.shape[:2]) < 0.3  # scattered invalid pixels, some blocks entirely
    full[holes] = np.nan
    z_full[holes] = 0.0
    features = rng.normal(size=(4, h, w)).astype(np.float32)
    got = warp(
        torch.from_numpy(features)[None],
        torch.from_numpy(full.astype(np.float32))[None],
        torch.from_numpy(z_full.astype(np.float32))[None],
    )[0].numpy()
    small, z_small = ref_resize(full, z_full, h, w)
    np.testing.assert_array_equal(got, ref_warp(features, small, z_small))


@pytest.mark.parametrize(
    ("size", "to"), [((24, 32), (7, 9)), ((24, 32), (12, 16)), ((12, 16), (24, 32)), ((20, 30), (6, 10))]
)
def test_resize_matches_reference_and_ignores_invalid_pixels(size, to):
    rng = np.random.default_rng(sum(size) + sum(to))
    shift, z = collision_field(rng, *size, fraction_invalid=0.35)
    shift[:4, :4] = np.nan  # one fully invalid corner
    z[:4, :4] = 0.0
    got, zgot = resize_shift(torch.from_numpy(shift)[None], torch.from_numpy(z)[None], to)
    expected, z_expected = ref_resize(shift, z, *to)
    np.testing.assert_array_equal(np.isnan(got[0].numpy()), np.isnan(expected))
    np.testing.assert_allclose(got[0].numpy(), expected, atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(zgot[0].numpy(), z_expected, atol=1e-9)
    # Pollution check: whatever an invalid pixel holds (NaN here, garbage there), the valid cells are the same.
    garbage = shift.copy()
    garbage[np.isnan(shift)] = 1e6
    again, _ = resize_shift(
        torch.from_numpy(np.where(np.isnan(shift), np.nan, garbage))[None], torch.from_numpy(z)[None], to
    )
    np.testing.assert_array_equal(again.numpy(), got.numpy())


def test_one_valid_tap_gives_its_own_shift_scaled():
    shift = torch.full((1, 2, 2, 2), float("nan"), dtype=torch.float64)
    shift[0, 1, 0] = torch.tensor([4.0, 2.0])
    z = torch.zeros(1, 2, 2, dtype=torch.float64)
    z[0, 1, 0] = 1.5
    small, zs = resize_shift(shift, z, (1, 1))
    assert small[0, 0, 0].tolist() == [2.0, 1.0]  # not dragged towards 0 by the three invalid pixels
    assert zs[0, 0, 0].item() == 1.5


# --------------------------------------------------------------------------------------- identity


@pytest.mark.parametrize("size", [(12, 16), (6, 8), (3, 4)])
def test_zero_motion_copies_features_exactly(size):
    rng = np.random.default_rng(2)
    depth = occluding_scene(rng)  # holes and a NaN: pixels without depth must stay put too
    P = random_pose(rng, shift=3.0)
    motions = t64(np.stack([np.eye(4), invert(P) @ P]))  # exactly I, and I up to 1e-16
    shift, z = compute_shift(torch.from_numpy(np.stack([depth, depth]).astype(np.float32)), motions, t64(K_SMALL))
    assert torch.equal(shift, torch.zeros_like(shift))
    features = torch.from_numpy(rng.normal(size=(2, 5, *size)).astype(np.float32))
    features[0, 0, 0, 0] = -0.0
    out = warp(features, shift, z)
    assert torch.equal(out.view(torch.int32), features.view(torch.int32))  # bit for bit, -0.0 included


def test_tiny_real_motion_is_not_static():
    T = make_pose(np.eye(3), [1e-6, 0.0, 0.0])
    depth = np.ones((12, 16))
    depth[3, 3] = 0.0
    shift, _ = compute_shift(t64(depth)[None], t64(T)[None], t64(K_SMALL))
    assert torch.isnan(shift[0, 3, 3]).all()  # a moving camera cannot place a pixel without depth


# ------------------------------------------------------------------------------------ multi-resolution


def test_eq4_scales_a_constant_field_exactly():
    shift = torch.empty(1, 48, 64, 2)
    shift[..., 0], shift[..., 1] = 12.0, -6.0
    z = torch.ones(1, 48, 64)
    for h, w in [(24, 32), (12, 16), (6, 8), (48, 64), (96, 128)]:
        small, _ = resize_shift(shift, z, (h, w))
        assert torch.equal(small[..., 0], torch.full((1, h, w), 12.0 * w / 64))
        assert torch.equal(small[..., 1], torch.full((1, h, w), -6.0 * h / 48))


@pytest.mark.parametrize("factor", [2, 4])
def test_warping_a_downsampled_map_equals_downsampling_the_warped_map(factor):
    """A wall parallel to the image and a sideways move shift every pixel by (8, 4) px: registering a
    pooled feature map at 1/factor resolution must give the pooled full-resolution registration."""
    H, W = 32, 48
    fx = 200.0
    K = np.array([[fx, 0, (W - 1) / 2], [0, fx, (H - 1) / 2], [0, 0, 1]])
    Z = 2.0
    T = make_pose(np.eye(3), [8 * Z / fx, 4 * Z / fx, 0.0])
    shift, z = compute_shift(torch.full((1, H, W), Z), t64(T)[None], t64(K))
    assert torch.allclose(
        shift[torch.isfinite(shift)],
        torch.tensor([8.0, 4.0]).repeat(int(torch.isfinite(shift[..., 0]).sum())),
        atol=1e-4,
    )
    full = torch.randn(1, 3, H, W)
    pooled_after = F.avg_pool2d(warp(full, shift, z), factor)
    warped_pooled = warp(F.avg_pool2d(full, factor), shift, z)
    torch.testing.assert_close(warped_pooled, pooled_after, atol=1e-6, rtol=1e-6)


# ------------------------------------------------------------------------------------------ gradients


def test_gradients_flow_into_the_winning_source_features():
    rng = np.random.default_rng(9)
    shift, z = collision_field(rng, 9, 13)
    s = torch.from_numpy(shift.astype(np.float32))[None]
    zt = torch.from_numpy(z.astype(np.float32))[None]
    features = torch.randn(1, 4, 9, 13, requires_grad=True)
    upstream = torch.randn(1, 4, 9, 13)
    (warp(features, s, zt) * upstream).sum().backward()
    # expected: each winning source receives the upstream gradient of the cell it won; others nothing
    expected = np.zeros((4, 9, 13), np.float32)
    ids = np.arange(9 * 13, dtype=np.float32).reshape(1, 9, 13)
    moved = ref_warp(ids, shift.astype(np.float32), z.astype(np.float32), fill=-1.0)[0]
    for cell, src in enumerate(moved.ravel()):
        if src >= 0:
            expected[:, int(src) // 13, int(src) % 13] = upstream[0, :, cell // 13, cell % 13].numpy()
    np.testing.assert_array_equal(features.grad[0].numpy(), expected)
    assert features.grad.abs().sum() > 0


def test_gradcheck_in_float64():
    rng = np.random.default_rng(4)
    shift, z = collision_field(rng, 5, 6)
    s, zt = torch.from_numpy(shift)[None], torch.from_numpy(z)[None]
    features = torch.randn(1, 2, 5, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: warp(f, s, zt), (features,))
    low = torch.randn(1, 2, 3, 3, dtype=torch.float64, requires_grad=True)  # through the resize
    assert torch.autograd.gradcheck(lambda f: warp(f, s, zt), (low,))


# --------------------------------------------------------------------------------- determinism, API


def test_same_result_for_any_thread_count_and_call():
    rng = np.random.default_rng(1)
    depth = torch.from_numpy(np.stack([occluding_scene(rng, 48, 64) for _ in range(2)]).astype(np.float32))
    T = t64(np.stack([random_pose(rng, 0.05, 0.1) for _ in range(2)]))
    K = t64(K_SMALL * [[4], [4], [1]])
    features = torch.randn(2, 8, 24, 32)
    threads = torch.get_num_threads()
    try:
        results = []
        for n in (1, 2, 1):
            torch.set_num_threads(n)
            results.append(warp(features, *compute_shift(depth, T, K)))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(results[0], r) for r in results[1:])


def test_shift_field_and_module_agree_with_warp():
    rng = np.random.default_rng(6)
    depth = torch.from_numpy(occluding_scene(rng, 24, 32).astype(np.float32))[None]
    T = t64(random_pose(rng, 0.05, 0.1))[None]
    K = t64(K_SMALL * [[2], [2], [1]])
    field = ShiftField.from_depth(depth, T, K)
    shift, z = compute_shift(depth, T, K)
    for size in [(24, 32), (12, 16), (6, 8)]:
        f = torch.randn(1, 3, *size)
        assert torch.equal(field.warp(f), warp(f, shift, z))
        assert torch.equal(FeatureWarp()(f, shift, z), warp(f, shift, z))
    assert torch.equal(FeatureWarp(rounding="trunc")(f, shift, z), warp(f, shift, z, rounding="trunc"))


def test_bad_inputs_are_clear_errors():
    depth = torch.ones(1, 12, 16)
    eye = torch.eye(4, dtype=torch.float64)[None]
    K = t64(K_SMALL)
    with pytest.raises(RegistrationError, match=r"depth must be \[B, H, W\]"):
        compute_shift(torch.ones(1, 1, 12, 16), eye, K)
    with pytest.raises(RegistrationError, match=r"T_cj_ci must be \[1, 4, 4\]"):
        compute_shift(depth, torch.eye(3)[None], K)
    with pytest.raises(RegistrationError, match=r"K must be \[3, 3\]"):
        compute_shift(depth, eye, torch.eye(4))
    shift, z = compute_shift(depth, eye, K)
    with pytest.raises(RegistrationError, match=r"features must be \[B, C, h, w\]"):
        warp(torch.ones(3, 12, 16), shift, z)
    with pytest.raises(RegistrationError, match=r"2 shift matrices for a batch of 1"):
        warp(torch.ones(1, 3, 12, 16), shift.expand(2, -1, -1, -1), z.expand(2, -1, -1))
    with pytest.raises(RegistrationError, match=r"rounding must be 'round' or 'trunc'"):
        warp(torch.ones(1, 3, 12, 16), shift, z, rounding="floor")
    with pytest.raises(RegistrationError, match=r"target_depth \(1, 5, 5\) does not match shift"):
        warp(torch.ones(1, 3, 12, 16), shift, torch.ones(1, 5, 5))
    bad = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    bad[1, 0, 3] = float("nan")
    with pytest.raises(RegistrationError, match=r"pose #1 is not a rigid transform: it holds NaN"):
        check_rigid(bad)
    bad[1] = torch.eye(4)
    bad[2, :3, :3] *= 1.1  # a scaled "rotation"
    with pytest.raises(RegistrationError, match=r"pose #2 is not a rigid transform: its rotation is not orthonormal"):
        check_rigid(bad)
    check_rigid(t64(random_pose(np.random.default_rng(0))))  # a good one passes
    # all-zero depth is not an error of the layer: every pixel is simply invalid (the stage refuses it)
    s0, z0 = compute_shift(torch.zeros(1, 12, 16), t64(make_pose(np.eye(3), [0.1, 0, 0]))[None], K)
    assert torch.isnan(s0).all() and (z0 == 0).all()
    assert (warp(torch.ones(1, 2, 12, 16), s0, z0) == EMPTY_FILL).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_gives_the_cpu_result():
    rng = np.random.default_rng(8)
    depth = torch.from_numpy(np.stack([occluding_scene(rng, 48, 64) for _ in range(3)]).astype(np.float32))
    T = t64(np.stack([random_pose(rng, 0.05, 0.1) for _ in range(3)] + [np.eye(4)]))[[0, 1, 3]]
    K = t64(K_SMALL * [[4], [4], [1]])
    features = torch.randn(3, 8, 24, 32)
    shift, z = compute_shift(depth, T, K)
    shift_c, z_c = compute_shift(depth.cuda(), T.cuda(), K.cuda())
    both = torch.isfinite(shift) & torch.isfinite(shift_c.cpu())
    torch.testing.assert_close(shift_c.cpu()[both], shift[both], atol=1e-4, rtol=0)
    # the same Δ gives the same warp and gradient on both devices, bit for bit (the z-buffer is exact)
    f_cpu, f_gpu = features.clone().requires_grad_(), features.cuda().requires_grad_()
    out = warp(f_cpu, shift_c.cpu(), z_c.cpu())
    out_c = warp(f_gpu, shift_c, z_c)
    assert torch.equal(out_c.cpu(), out)
    out.sum().backward()
    out_c.sum().backward()
    assert torch.equal(f_gpu.grad.cpu(), f_cpu.grad)


# ------------------------------------------------------------------------------- simulator frames


def sim_pair(raw_path: Path, i: int, j: int, source: str = "gt_pose") -> dict[str, np.ndarray]:
    group = zarr.open_group(str(raw_path), mode="r")["field_0000_000"]
    E = np.asarray(group.attrs["T_base_camera"])
    poses = np.asarray(group[source][:])
    return {
        "depth_i": group["depth"][i].astype(np.float32) / 1000,
        "depth_j": group["depth"][j].astype(np.float32) / 1000,
        "label_i": group["label"][i],
        "label_j": group["label"][j],
        "T": relative_camera_motion(t64(E), t64(poses[i]), t64(poses[j])).numpy(),
        "K": np.asarray(group.attrs["K"]),
    }


def covisible_agreement(
    pair: dict[str, np.ndarray], shift: torch.Tensor, z: torch.Tensor
) -> tuple[float, float, float, int]:
    """(share within 1 cm of warped z_j vs depth_j, same for raw depth_i, label agreement, co-visible pixels)."""
    H, W = pair["depth_j"].shape
    as_map = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).view(1, 1, H, W)  # noqa: E731
    warped_z = warp(as_map(z[0].numpy()), shift, z, fill=0.0)[0, 0].numpy()
    warped_d = warp(as_map(pair["depth_i"]), shift, z, fill=0.0)[0, 0].numpy()
    warped_label = warp(as_map(pair["label_i"]), shift, z, fill=255.0)[0, 0].numpy()
    covisible = (warped_z > 0) & (pair["depth_j"] > 0)
    near = float((np.abs(warped_z - pair["depth_j"])[covisible] < 0.01).mean())
    near_raw = float((np.abs(warped_d - pair["depth_j"])[covisible] < 0.01).mean())
    labelled = covisible & (warped_label != 255) & (pair["label_j"] != 255)
    agree = float((warped_label[labelled] == pair["label_j"][labelled]).mean()) if labelled.any() else float("nan")
    return near, near_raw, agree, int(covisible.sum())


@pytest.mark.parametrize(("i", "j"), [(0, 5), (5, 0), (5, 10), (0, 10), (3, 4)])
def test_simulator_frames_reproduce_target_depth_and_labels(registration_sim, i, j):
    """Warping frame i into frame j with ground-truth poses reproduces frame j.

    Which depth: Δ is computed from the *sensor* depth of frame i (noise ~1.6 mm at 0.9 m, holes), as
    the register stage does; what is warped and compared with depth_j is z_j, the depth of each
    source point *in camera j* (Δ's third channel), not depth_i: the camera rises, sinks and tilts
    between frames, so depth_i differs from depth_j by the motion along the optical axis (only ~80 %
    of co-visible pixels within 1 cm over 5 frames, ~99 % for z_j). Co-visible: warped z_j and a
    depth_j reading at the same cell. The remaining misses are depth edges, where rounding to the
    nearest cell puts a leaf's value on a soil pixel, and sensor noise.
    """
    pair = sim_pair(registration_sim, i, j)
    shift, z = compute_shift(torch.from_numpy(pair["depth_i"])[None], t64(pair["T"])[None], t64(pair["K"]))
    near, near_raw, agree, n = covisible_agreement(pair, shift, z)
    assert n > 0.4 * pair["depth_j"].size
    assert near >= 0.95, f"only {near:.3f} of co-visible pixels within 1 cm"
    if i % 5 == 0 and j % 5 == 0:  # both frames labelled
        assert agree >= 0.98, f"labels agree at only {agree:.4f}"
    if abs(i - j) >= 5:
        assert near_raw < near  # why z_j and not depth_i is compared


# ------------------------------------------------------------------------------------ a real frame


needs_tum = pytest.mark.skipif(
    not TUM.is_dir(), reason=f"the real TUM frame {TUM} is absent (it lives beside the project)"
)


@pytest.fixture(scope="module")
def tum_frame() -> tuple[np.ndarray, np.ndarray]:
    depth = cv2.imread(str(TUM / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    colour = cv2.cvtColor(cv2.imread(str(TUM / "TUM_color.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert depth.dtype == np.uint16 and depth.shape == (480, 640)
    return depth.astype(np.float32) / 5000.0, colour  # TUM: 5000 units per metre


@needs_tum
def test_real_frame_pure_rotation_is_the_homography(tum_frame):
    """A camera that only rotates moves every pixel by the homography K R K^-1, whatever its depth."""
    depth, _ = tum_frame
    R = Rotation.from_rotvec(np.deg2rad([1.0, -2.5, 0.7])).as_matrix()
    shift, z = compute_shift(torch.from_numpy(depth)[None], t64(make_pose(R, [0, 0, 0]))[None], t64(TUM_K))
    v, u = np.mgrid[0:480, 0:640]
    q = np.einsum(
        "ij,hwj->hwi", TUM_K @ R @ np.linalg.inv(TUM_K), np.stack([u, v, np.ones_like(u)], -1).astype(np.float64)
    )
    expected = np.stack([q[..., 0] / q[..., 2] - u, q[..., 1] / q[..., 2] - v], -1)
    inside = (
        (depth > 0) & (np.abs(expected[..., 0] + u - 319.5) < 319.9) & (np.abs(expected[..., 1] + v - 239.5) < 239.9)
    )
    got = shift[0].numpy()
    assert np.isfinite(got[..., 0][inside]).all() and np.isnan(got[..., 0][depth == 0]).all()
    np.testing.assert_allclose(got[inside], expected[inside], atol=2e-3)
    assert (depth == 0).mean() > 0.01  # a real frame with holes


@needs_tum
def test_real_frame_warp_matches_numpy_reprojection(tum_frame):
    """Known motion (2 deg, 6 cm): Δ and z_j equal data_schema.geometry's re-projection, and the warped
    colour image equals an independent numpy forward splat (lexsort z-buffer) of the same Δ."""
    depth, colour = tum_frame
    T = make_pose(Rotation.from_rotvec(np.deg2rad([0.5, 2.0, -0.3])), [0.06, -0.02, 0.03])
    shift, z = compute_shift(torch.from_numpy(depth)[None], t64(T)[None], t64(TUM_K))
    s, zz = shift[0].numpy(), z[0].numpy()
    uv, zj = project(transform_points(T, depth_to_points(depth.astype(np.float64), TUM_K)), TUM_K)
    v, u = np.mgrid[0:480, 0:640]
    ok = (
        (depth > 0) & (zj > 0) & (uv[..., 0] > -0.5) & (uv[..., 0] < 639.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < 479.5)
    )
    borderline = (
        (np.abs(uv[..., 0] + 0.5) < 1e-3)
        | (np.abs(uv[..., 0] - 639.5) < 1e-3)
        | (np.abs(uv[..., 1] + 0.5) < 1e-3)
        | (np.abs(uv[..., 1] - 479.5) < 1e-3)
    )
    np.testing.assert_array_equal(np.isfinite(s[..., 0])[~borderline], ok[~borderline])
    np.testing.assert_allclose(s[ok], (uv - np.stack([u, v], -1))[ok], atol=2e-3)
    np.testing.assert_allclose(zz[ok], zj[ok], rtol=1e-6)
    # independent z-buffer: sort the landing sources by (cell, z_j, index), keep the first of each cell
    valid = np.isfinite(s[..., 0]).ravel()
    cx = np.floor(np.float32(u.ravel()) + s[..., 0].ravel() + np.float32(0.5))
    cy = np.floor(np.float32(v.ravel()) + s[..., 1].ravel() + np.float32(0.5))
    src = np.flatnonzero(valid)
    cell = (cy[src] * 640 + cx[src]).astype(np.int64)
    order = np.lexsort((src, zz.ravel()[src], cell))
    first = np.ones(len(order), bool)
    first[1:] = cell[order][1:] != cell[order][:-1]
    expected = np.full((3, 480 * 640), EMPTY_FILL, np.float32)
    expected[:, cell[order][first]] = colour.reshape(-1, 3).T.astype(np.float32)[:, src[order][first]]
    got = warp(torch.from_numpy(colour.astype(np.float32)).permute(2, 0, 1)[None].contiguous(), shift, z)
    np.testing.assert_array_equal(got[0].reshape(3, -1).numpy(), expected)
    assert (cell[order][~first]).size > 1000  # the real scene has occlusions / collisions
