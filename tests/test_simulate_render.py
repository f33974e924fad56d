"""The simulator's rendering core: procedural scenes, ray-cast ground truth, and sensor models."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stages.simulate.config import ColourNoise, DepthNoise, FieldParams, SceneParams
from stages.simulate.motion import intrinsics
from stages.simulate.render import RenderedFrame, look_at, render, reproject_depth, shade
from stages.simulate.scene import CLASS_NAMES, Scene, build_scene
from stages.simulate.sensors import ColourState, advance_colour_state, colour_sensor, depth_sensor, saturated_glare

W, H = 128, 96
K = intrinsics(W, H, 69.0)
NADIR = look_at([1.0, 0.0, 0.9], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0])
SIDE = look_at([1.0, 0.115, 0.8], [1.0, 1.0, 0.8], [0.0, 0.0, 1.0])
QUIET_DEPTH = DepthNoise(
    sigma_at_1m=0.0, edge_holes=0.0, dark_dropout=0.0, random_dropout=0.0, disparity_step_px=0.0, flying_pixels=0.0
)
QUIET_COLOUR = ColourNoise(vignetting=0.0, read_noise=0.0, shot_noise=0.0, glare_probability=0.0)


@pytest.fixture(scope="module")
def field_scene() -> Scene:
    return build_scene("field", SceneParams(), FieldParams(), 2.0, np.random.default_rng(7))


@pytest.fixture(scope="module")
def glasshouse_scene() -> Scene:
    return build_scene("glasshouse", SceneParams(), FieldParams(), 2.0, np.random.default_rng(7))


# ----------------------------------------------------------------------------------------------
# Scenes
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["field", "glasshouse"])
def test_scene_is_deterministic_given_the_seed(preset: str) -> None:
    a, b = (build_scene(preset, SceneParams(), FieldParams(), 1.5, np.random.default_rng(3)) for _ in range(2))
    c = build_scene(preset, SceneParams(), FieldParams(), 1.5, np.random.default_rng(4))
    for name in ("vertices", "triangles", "triangle_class", "triangle_albedo", "triangle_instance", "triangle_gloss"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


@pytest.mark.parametrize("preset", ["field", "glasshouse"])
def test_scene_contains_every_class_with_valid_arrays(preset: str, request: pytest.FixtureRequest) -> None:
    scene: Scene = request.getfixturevalue(f"{preset}_scene")
    assert scene.class_names == CLASS_NAMES[preset]
    assert set(np.unique(scene.triangle_class)) == set(range(len(scene.class_names)))
    assert scene.vertices.dtype == np.float32 and scene.triangles.dtype == np.int32
    assert scene.triangle_class.dtype == np.uint8 and scene.triangle_instance.dtype == np.int32
    assert scene.triangles.min() >= 0 and scene.triangles.max() < len(scene.vertices)
    assert np.isfinite(scene.vertices).all()
    assert scene.triangle_albedo.min() >= 0.0 and scene.triangle_albedo.max() <= 1.0
    # objects of the foreground classes carry an instance id; soil/background mostly does not
    assert (scene.triangle_instance[scene.triangle_class > 0] >= 0).all()


def test_field_layout_follows_the_world_frame(field_scene: Scene) -> None:
    crop = field_scene.vertices[field_scene.triangles[field_scene.triangle_class == 1, 0]]
    # rows along x at multiples of the row spacing, within the soil strip, on the ground
    offsets = crop[:, 1] / FieldParams().row_spacing
    assert np.abs(offsets - np.round(offsets)).max() * FieldParams().row_spacing < 0.25
    assert crop[:, 0].min() > -1.2 and crop[:, 0].max() < 3.2  # plants cover x in [-1, length + 1]
    assert crop[:, 2].max() < 0.3


def test_scene_pickles_without_its_raycaster(glasshouse_scene: Scene) -> None:
    before = render(glasshouse_scene, SIDE, K, W, H)  # builds and caches the Embree scene
    copy = pickle.loads(pickle.dumps(glasshouse_scene))
    after = render(copy, SIDE, K, W, H)
    assert np.array_equal(before.depth, after.depth) and np.array_equal(before.label, after.label)


def test_long_scene_stays_within_the_triangle_budget() -> None:
    for preset in ("field", "glasshouse"):
        scene = build_scene(preset, SceneParams(), FieldParams(), 10.0, np.random.default_rng(0))
        assert scene.num_triangles < 1_500_000, preset


def test_unknown_preset_is_rejected() -> None:
    with pytest.raises(ValueError, match="preset"):
        build_scene("orchard", SceneParams(), FieldParams(), 2.0, np.random.default_rng(0))


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------


def test_nadir_field_render_sees_soil_crop_and_weeds(field_scene: Scene) -> None:
    frame = render(field_scene, NADIR, K, W, H)
    assert frame.depth.shape == (H, W) and frame.depth.dtype == np.float32
    assert frame.label.dtype == np.uint8 and frame.instance.dtype == np.int32
    in_range = (frame.depth > 0.6) & (frame.depth < 1.0)
    assert in_range.mean() > 0.95
    counts = np.bincount(frame.label.ravel(), minlength=3)
    assert counts[1] > 0.02 * frame.label.size and counts[2] > 0
    assert (frame.instance[frame.label > 0] >= 0).all()


def _visible_centroid_checks(
    scene: Scene, T_world_camera: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Triangles whose centroid is visible and whose nearest pixel centre lies well inside them.

    Visibility comes from an independent ray cast from the camera centre *to the centroid*; the
    expected depth is where the pixel's own pinhole ray meets the triangle's plane, computed here
    with plain numpy. Returns (v, u, expected z, expected class) of the checked pixels.
    """
    Kc = intrinsics(width, height, 69.0)
    T_cw = np.linalg.inv(T_world_camera)
    tri_w = scene.vertices[scene.triangles].astype(np.float64)
    tri_c = tri_w @ T_cw[:3, :3].T + T_cw[:3, 3]
    cen = tri_c.mean(1)
    z = cen[:, 2]
    front = (tri_c[..., 2] > 0.05).all(1)
    uv = (tri_c[..., :2] / tri_c[..., 2:3]) * [Kc[0, 0], Kc[1, 1]] + [Kc[0, 2], Kc[1, 2]]
    cuv = cen[:, :2] / np.maximum(z[:, None], 1e-9) * [Kc[0, 0], Kc[1, 1]] + [Kc[0, 2], Kc[1, 2]]
    pix = np.rint(cuv)
    inside = front & (pix[:, 0] >= 0) & (pix[:, 0] < width) & (pix[:, 1] >= 0) & (pix[:, 1] < height)
    # barycentric coordinates of the pixel centre in the projected triangle: all > 0.1 = well inside
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    ok_den = np.abs(den) > 4.0  # projected area > 2 px^2
    den = np.where(ok_den, den, 1.0)
    l1 = ((b[:, 1] - c[:, 1]) * (pix[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (pix[:, 1] - c[:, 1])) / den
    l2 = ((c[:, 1] - a[:, 1]) * (pix[:, 0] - c[:, 0]) + (a[:, 0] - c[:, 0]) * (pix[:, 1] - c[:, 1])) / den
    l3 = 1 - l1 - l2
    candidate = np.flatnonzero(inside & ok_den & (np.minimum(np.minimum(l1, l2), l3) > 0.1))

    import open3d as o3d

    origin = T_world_camera[:3, 3]
    cen_w = tri_w[candidate].mean(1)
    rays = np.hstack([np.tile(origin, (len(candidate), 1)), cen_w - origin]).astype(np.float32)
    hit = scene.raycaster.cast_rays(o3d.core.Tensor(rays))
    visible = (np.abs(hit["t_hit"].numpy() - 1.0) < 1e-4) & (hit["primitive_ids"].numpy() == candidate)
    chosen = candidate[visible]

    p = tri_c[chosen]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    d = np.column_stack([(pix[chosen] - [Kc[0, 2], Kc[1, 2]]) / [Kc[0, 0], Kc[1, 1]], np.ones(len(chosen))])
    z_plane = (normal * p[:, 0]).sum(1) / (normal * d).sum(1)
    # The point seen at that pixel centre must itself be unoccluded (a thin string may cross the
    # pixel but miss the centroid): cast camera -> point, again independently of the renderer.
    point_w = (z_plane[:, None] * d) @ T_world_camera[:3, :3].T + origin
    rays = np.hstack([np.tile(origin, (len(chosen), 1)), point_w - origin]).astype(np.float32)
    hit = scene.raycaster.cast_rays(o3d.core.Tensor(rays))
    seen = (np.abs(hit["t_hit"].numpy() - 1.0) < 1e-4) & (hit["primitive_ids"].numpy() == chosen)
    chosen, z_plane = chosen[seen], z_plane[seen]
    px = pix[chosen].astype(int)
    return px[:, 1], px[:, 0], z_plane, scene.triangle_class[chosen]


@pytest.mark.parametrize("preset", ["field", "glasshouse"])
def test_depth_and_labels_agree_with_pinhole_projection(preset: str, request: pytest.FixtureRequest) -> None:
    scene: Scene = request.getfixturevalue(f"{preset}_scene")
    pose = NADIR if preset == "field" else SIDE
    w, h = 640, 480  # full size: scene triangles must span several pixels for the check to bite
    frame = render(scene, pose, intrinsics(w, h, 69.0), w, h)
    v, u, z, cls = _visible_centroid_checks(scene, pose, w, h)
    assert len(z) > 150 and (cls > 0).sum() > 20
    depth_ok = np.abs(frame.depth[v, u] - z) < 1e-3
    label_ok = frame.label[v, u] == cls
    assert depth_ok.mean() > 0.995, f"{(~depth_ok).sum()} of {len(z)} depths off"
    assert label_ok.mean() > 0.995, f"{(~label_ok).sum()} of {len(z)} labels off"
    # float32 rays and hits: typically far below the 1 mm tolerance
    assert np.median(np.abs(frame.depth[v, u] - z)) < 1e-4


def test_normals_are_unit_and_face_the_camera(glasshouse_scene: Scene) -> None:
    frame = render(glasshouse_scene, SIDE, K, W, H)
    valid = frame.depth > 0
    n = frame.normal[valid]
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-3)
    assert np.all((n * frame.view_dir[valid]).sum(1) < 0.05)
    assert np.all(frame.normal[~valid] == 0)


def test_rays_that_miss_everything_read_as_empty(field_scene: Scene) -> None:
    sky = look_at([1.0, 0.0, 0.9], [1.0, 0.0, 5.0], [1.0, 0.0, 0.0])
    frame = render(field_scene, sky, K, W, H)
    assert (frame.depth == 0).all() and (frame.label == 0).all() and (frame.instance == -1).all()
    assert (frame.albedo == 0).all()


def _flat_frame(normal: tuple[float, float, float], albedo: float = 0.5, gloss: float = 0.0) -> RenderedFrame:
    n = np.broadcast_to(np.asarray(normal, np.float32), (H, W, 3)).copy()
    return RenderedFrame(
        depth=np.ones((H, W), np.float32),
        label=np.zeros((H, W), np.uint8),
        albedo=np.full((H, W, 3), albedo, np.float32),
        normal=n,
        instance=np.full((H, W), -1, np.int32),
        gloss=np.full((H, W), gloss, np.float32),
        view_dir=np.broadcast_to(np.float32([0, 0, -1]), (H, W, 3)).copy(),
    )


def test_shade_follows_lambert_and_adds_glints_only_on_glossy_surfaces() -> None:
    up = _flat_frame((0, 0, 1))
    lit = shade(up, np.array([0.0, 0.0, 1.0]), ambient=0.3, diffuse=0.7, specular=0.0)
    grazing = shade(up, np.array([1.0, 0.0, 0.2]), ambient=0.3, diffuse=0.7, specular=0.0)
    below = shade(up, np.array([0.0, 0.0, -1.0]), ambient=0.3, diffuse=0.7, specular=0.0)
    assert np.allclose(lit, 0.5 * 1.0, atol=1e-5)
    assert np.allclose(below, 0.5 * 0.3, atol=1e-5)
    assert below.mean() < grazing.mean() < lit.mean()
    matte = shade(up, np.array([0.0, 0.0, 1.0]), specular=0.5)
    glossy = shade(_flat_frame((0, 0, 1), gloss=1.0), np.array([0.0, 0.0, 1.0]), specular=0.5)
    assert glossy.mean() > matte.mean() + 0.4


# ----------------------------------------------------------------------------------------------
# Depth sensor
# ----------------------------------------------------------------------------------------------


def test_depth_sensor_quantises_to_millimetres_and_clips_the_range() -> None:
    depth = np.array([[0.0, 0.2, 0.5, 1.2344, 1.2346, 2.9, 3.5]], np.float32).repeat(4, 0)
    out = depth_sensor(depth, np.full(depth.shape + (3,), 0.5, np.float32), QUIET_DEPTH, np.random.default_rng(0))
    assert out.dtype == np.uint16
    assert out[0].tolist() == [0, 0, 500, 1234, 1235, 2900, 0]


@pytest.mark.parametrize("z", [1.0, 2.0])
def test_depth_noise_std_grows_with_range_squared(z: float) -> None:
    cfg = DepthNoise(sigma_at_1m=0.002, edge_holes=0.0, dark_dropout=0.0, random_dropout=0.0, disparity_step_px=0.0)
    depth = np.full((192, 256), z, np.float32)
    out = depth_sensor(depth, np.full((192, 256, 3), 0.5, np.float32), cfg, np.random.default_rng(1))
    err_mm = out.astype(np.float64) - z * 1000
    expected = np.hypot(2.0 * z * z, np.sqrt(1 / 12))  # noise plus the 1 mm quantisation
    assert abs(err_mm.mean()) < 0.1 * expected
    assert abs(err_mm.std() - expected) < 0.1 * expected
    # slightly spatially correlated, as stereo matching makes it
    corr = np.corrcoef(err_mm[:, :-1].ravel(), err_mm[:, 1:].ravel())[0, 1]
    assert 0.1 < corr < 0.8


def test_depth_sensor_loses_edges_and_dark_surfaces_only() -> None:
    depth = np.full((64, 64), 1.0, np.float32)
    depth[:, 32:] = 0.8  # a 20 cm step
    bright = np.full((64, 64, 3), 0.5, np.float32)
    edges = DepthNoise(sigma_at_1m=0.0, edge_holes=1.0, dark_dropout=0.0, random_dropout=0.0, flying_pixels=0.0)
    out = depth_sensor(depth, bright, edges, np.random.default_rng(0))
    assert (out[:, 30:33] == 0).all()  # the jump plus its leftward stereo shadow
    assert (out[:, :27] > 0).all() and (out[:, 35:] > 0).all()

    dark = bright.copy()
    dark[:16] = 0.03  # below DepthNoise.dark_albedo (0.05)
    darkcfg = DepthNoise(sigma_at_1m=0.0, edge_holes=0.0, dark_dropout=1.0, random_dropout=0.0, disparity_step_px=0.0)
    out = depth_sensor(np.full((64, 64), 1.0, np.float32), dark, darkcfg, np.random.default_rng(0))
    assert (out[:16] == 0).all() and (out[16:] == 1000).all()


def test_depth_noise_is_correlated_over_the_configured_length_at_the_configured_share() -> None:
    """At 640 px width the correlated share decays as exp(-r^2 / L^2): share / e at L pixels."""
    cfg = DepthNoise(
        sigma_at_1m=0.004,
        correlation_px=5.0,
        correlated_share=0.7,
        edge_holes=0.0,
        dark_dropout=0.0,
        random_dropout=0.0,
        disparity_step_px=0.0,
    )
    depth = np.full((480, 640), 1.0, np.float32)
    err = depth_sensor(depth, np.full((480, 640, 3), 0.5, np.float32), cfg, np.random.default_rng(2)).astype(np.float64)
    err -= err.mean()
    var = (err**2).mean()
    assert np.sqrt(var) == pytest.approx(np.hypot(4.0, np.sqrt(1 / 12)), rel=0.1)
    rho = {r: float((err[:, :-r] * err[:, r:]).mean() / var) for r in (1, 5, 15)}
    noise_share = 16.0 / (16.0 + 1 / 12)  # the millimetre rounding is white
    assert rho[1] == pytest.approx(0.7 * np.exp(-1 / 25) * noise_share, abs=0.05)
    assert rho[5] == pytest.approx(0.7 * np.exp(-1) * noise_share, abs=0.05)
    assert abs(rho[15]) < 0.05


def test_depth_is_quantised_in_disparity_steps() -> None:
    cfg = DepthNoise(sigma_at_1m=0.0, edge_holes=0.0, dark_dropout=0.0, random_dropout=0.0, flying_pixels=0.0)
    depth = np.linspace(0.5, 2.9, 4000, dtype=np.float32).reshape(40, 100)
    out = depth_sensor(depth, np.full(depth.shape + (3,), 0.5, np.float32), cfg, np.random.default_rng(0)) / 1000.0
    disparity = cfg.focal_baseline / out
    steps = disparity / cfg.disparity_step_px
    # every reading is f b / (k step) for an integer k, up to the millimetre rounding of the published depth
    k = np.rint(steps)
    assert (np.abs(out - cfg.focal_baseline / (k * cfg.disparity_step_px)) <= 0.0005 + 1e-6).all()
    levels = np.unique(out.round(4))
    assert len(levels) < 0.3 * depth.size  # coarse steps, growing with range: ~26 mm at 2.9 m
    gaps = np.diff(levels)
    assert gaps[levels[1:] > 2.5].min() > 0.015 and gaps[levels[1:] < 0.6].max() < 0.002


def test_flying_pixels_blend_foreground_and_background_at_edges() -> None:
    depth = np.full((64, 64), 1.0, np.float32)
    depth[:, 32:] = 0.8
    cfg = DepthNoise(
        sigma_at_1m=0.0, edge_holes=0.0, dark_dropout=0.0, random_dropout=0.0, disparity_step_px=0.0, flying_pixels=1.0
    )
    out = depth_sensor(depth, np.full((64, 64, 3), 0.5, np.float32), cfg, np.random.default_rng(0)) / 1000.0
    band = out[:, 30:33]
    assert ((band >= 0.8) & (band <= 1.0)).all()
    assert ((band > 0.805) & (band < 0.995)).mean() > 0.5  # mixed readings rather than either surface
    assert (out[:, :29] == 1.0).all() and (out[:, 34:] == 0.8).all()  # away from the edge untouched
    none = (
        depth_sensor(
            depth,
            np.full((64, 64, 3), 0.5, np.float32),
            cfg.model_copy(update={"flying_pixels": 0.0}),
            np.random.default_rng(0),
        )
        / 1000.0
    )
    assert np.isin(none, [0.8, 1.0]).all()


@pytest.mark.parametrize("preset", ["field", "glasshouse"])
def test_reprojected_depth_matches_a_render_at_the_offset_pose(preset: str, request: pytest.FixtureRequest) -> None:
    """The colour-depth time offset warps the rendered depth to the depth imager's pose instead of casting
    again: it must agree with a real render there, except within a pixel or two of occlusion edges."""
    scene: Scene = request.getfixturevalue(f"{preset}_scene")
    pose = NADIR if preset == "field" else SIDE
    w, h = 320, 240
    Kw = intrinsics(w, h, 69.0)
    moved = pose.copy()
    moved[:3, 3] += [0.008, 0.003, 0.002]  # 20 ms at 0.4 m/s plus sway and bounce
    before, after = render(scene, pose, Kw, w, h), render(scene, moved, Kw, w, h)
    warped, albedo = reproject_depth(before.depth, before.albedo, Kw, np.linalg.inv(moved) @ pose)
    import cv2

    box = np.ones((5, 5), np.uint8)
    edge = cv2.dilate(after.depth, box) - cv2.erode(after.depth, box) > 0.03  # within 2 px of a > 3 cm jump
    both = (warped > 0) & (after.depth > 0)
    err = np.abs(warped - after.depth)
    stale = np.abs(before.depth - after.depth)
    assert both.mean() > 0.9
    assert np.median(err[both]) < 0.001
    assert (err[both & ~edge] < 0.01).mean() > 0.98  # the glasshouse view is ~45 % edge pixels at 320x240
    assert np.median(err[both]) < 0.5 * np.median(stale[both])  # much better than not warping
    assert np.array_equal(reproject_depth(before.depth, before.albedo, Kw, np.eye(4))[0], before.depth)
    assert albedo.shape == before.albedo.shape


def test_depth_sensor_is_deterministic_given_the_rng() -> None:
    depth = np.random.default_rng(5).uniform(0.3, 2.5, (48, 64)).astype(np.float32)
    albedo = np.random.default_rng(6).uniform(0, 0.5, (48, 64, 3)).astype(np.float32)
    a, b = (depth_sensor(depth, albedo, DepthNoise(), np.random.default_rng(9)) for _ in range(2))
    c = depth_sensor(depth, albedo, DepthNoise(), np.random.default_rng(10))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert 0 < (a == 0).mean() < 0.8


# ----------------------------------------------------------------------------------------------
# Colour sensor
# ----------------------------------------------------------------------------------------------


def _stripes(vertical: bool) -> np.ndarray:
    """Radiance with 4 px stripes: vertical stripes vary along u, horizontal ones along v."""
    idx = np.arange(W)[None, :] if vertical else np.arange(H)[:, None]
    img = np.where((idx // 4) % 2 == 0, 0.05, 0.4).astype(np.float32)
    return np.repeat(np.broadcast_to(img, (H, W))[..., None], 3, axis=2).copy()


def test_colour_sensor_is_deterministic_uint8_rgb() -> None:
    rad = np.random.default_rng(0).uniform(0, 0.5, (H, W, 3)).astype(np.float32)
    state = ColourState()
    a, b = (colour_sensor(rad, state, ColourNoise(), (2.0, 1.0), np.random.default_rng(1)) for _ in range(2))
    c = colour_sensor(rad, state, ColourNoise(), (2.0, 1.0), np.random.default_rng(2))
    assert a.dtype == np.uint8 and a.shape == (H, W, 3)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_motion_blur_acts_only_when_large_and_along_the_motion() -> None:
    vertical = _stripes(vertical=True)
    state = ColourState()

    def shot(img: np.ndarray, blur: tuple[float, float]) -> np.ndarray:
        return colour_sensor(img, state, QUIET_COLOUR, blur, np.random.default_rng(0)).astype(np.float64)

    still = shot(vertical, (0.0, 0.0))
    assert np.array_equal(still, shot(vertical, (0.3, 0.2)))  # below half a pixel: untouched
    assert np.abs(shot(vertical, (8.0, 0.0)) - still).mean() > 20  # across the stripes: smeared
    assert np.abs(shot(vertical, (0.0, 8.0)) - still).mean() < 1  # along them: nothing to smear
    horizontal = _stripes(vertical=False)
    assert np.abs(shot(horizontal, (0.0, 8.0)) - shot(horizontal, (0.0, 0.0))).mean() > 20


def test_exposure_noise_vignetting_and_glare_move_the_image_as_expected() -> None:
    flat = np.full((H, W, 3), 0.1, np.float32)
    base = colour_sensor(flat, ColourState(), QUIET_COLOUR, (0, 0), np.random.default_rng(0)).astype(float)
    brighter = colour_sensor(flat, ColourState(exposure=0.3), QUIET_COLOUR, (0, 0), np.random.default_rng(0))
    assert brighter.astype(float).mean() > base.mean() + 5
    assert base.std() == 0  # no noise, no vignetting: perfectly flat
    noisy = colour_sensor(
        flat, ColourState(), ColourNoise(vignetting=0.0, glare_probability=0.0), (0, 0), np.random.default_rng(0)
    ).astype(float)
    assert 0.5 < noisy.std() < 10 and abs(noisy.mean() - base.mean()) < 1
    vign = colour_sensor(
        flat,
        ColourState(),
        ColourNoise(vignetting=0.4, read_noise=0.0, shot_noise=0.0, glare_probability=0.0),
        (0, 0),
        np.random.default_rng(0),
    )
    assert vign[0, 0].mean() < vign[H // 2, W // 2].mean() - 10
    glare = colour_sensor(
        flat,
        ColourState(),
        ColourNoise(vignetting=0.0, read_noise=0.0, shot_noise=0.0, glare_probability=1.0),
        (0, 0),
        np.random.default_rng(0),
    )
    assert glare.astype(float).mean() > base.mean() + 10


@pytest.mark.parametrize("preset", ["field", "glasshouse"])
def test_ordinary_rendering_leaves_no_plant_pixel_saturated_in_all_channels(
    preset: str, request: pytest.FixtureRequest
) -> None:
    """The contract behind ColourNoise.labelled_glare: R == G == B == 255 marks a glare patch, because the
    ordinary pipeline (glare_probability = 0) does not clip plants white, even a little over-exposed."""
    scene: Scene = request.getfixturevalue(f"{preset}_scene")
    pose = NADIR if preset == "field" else SIDE
    w, h = 320, 240
    frame = render(scene, pose, intrinsics(w, h, 69.0), w, h)
    plant = frame.label > 0
    for exposure in (0.0, 0.3):
        for light in ([0.3, 0.2, 0.93], [0.0, 0.0, 1.0]):
            rgb = colour_sensor(
                shade(frame, np.array(light)),
                ColourState(exposure=exposure),
                ColourNoise(glare_probability=0.0),
                (0, 0),
                np.random.default_rng(0),
            )
            assert ((rgb == 255).all(axis=-1) & plant).mean() < 1e-4 * plant.mean() + 1e-9


def test_saturated_glare_patches_are_exactly_the_white_pixels(glasshouse_scene: Scene) -> None:
    frame = render(glasshouse_scene, SIDE, K, W, H)
    rgb = colour_sensor(
        shade(frame, np.array([0.3, 0.2, 0.93])),
        ColourState(),
        ColourNoise(glare_probability=0.0),
        (0, 0),
        np.random.default_rng(0),
    )
    for seed in range(5):
        out, mask = saturated_glare(rgb, frame.label, (0.15, 0.30), np.random.default_rng(seed))
        assert np.array_equal(mask, (out == 255).all(axis=-1))
        assert 0.15 <= mask.mean() <= 0.30 + 1.0 / mask.size
        assert (out.astype(int) >= rgb.astype(int)).all()
    again, _ = saturated_glare(rgb, frame.label, (0.15, 0.30), np.random.default_rng(4))
    assert np.array_equal(again, out)


def test_colour_state_random_walk() -> None:
    cfg = ColourNoise()
    still = advance_colour_state(
        ColourState(), ColourNoise(exposure_drift=0, white_balance_drift=0), 0.1, np.random.default_rng(0)
    )
    assert still == ColourState()
    finals = []
    for seed in range(200):
        rng = np.random.default_rng(seed)
        s = ColourState()
        for _ in range(15):  # one second at 15 fps
            s = advance_colour_state(s, cfg, 1 / 15, rng)
        finals.append(s.exposure)
    assert abs(np.std(finals) - cfg.exposure_drift) < 0.3 * cfg.exposure_drift
    a = advance_colour_state(ColourState(), cfg, 0.1, np.random.default_rng(3))
    assert a == advance_colour_state(ColourState(), cfg, 0.1, np.random.default_rng(3))


# ----------------------------------------------------------------------------------------------
# Cast shadows
# ----------------------------------------------------------------------------------------------


def _flat_ground(half: float = 3.0, with_post: bool = False) -> Scene:
    """A 6 x 6 m soil square at z = 0, optionally with a 0.1 m square post 0.5 m tall at the origin."""
    v = [[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]]
    t = [[0, 1, 2], [0, 2, 3]]
    if with_post:  # the post's top face only: enough to block a sun ray from below
        v += [[-0.05, -0.05, 0.5], [0.05, -0.05, 0.5], [0.05, 0.05, 0.5], [-0.05, 0.05, 0.5]]
        t += [[4, 5, 6], [4, 6, 7]]
    n = len(t)
    return Scene(
        vertices=np.array(v, np.float32),
        triangles=np.array(t, np.int32),
        triangle_class=np.zeros(n, np.uint8),
        triangle_albedo=np.full((n, 3), 0.4, np.float32),
        triangle_instance=np.full(n, -1, np.int32),
        class_names=["soil"],
    )


@given(x=st.floats(-0.4, 0.4), y=st.floats(-0.3, 0.3), elevation=st.floats(40, 89), azimuth=st.floats(0, 360))
@settings(max_examples=15, deadline=None)
def test_an_occluders_shadow_is_its_footprint_cast_along_the_sun(x, y, elevation, azimuth):
    """A 0.2 m box 0.6 m above flat ground: the shadowed ground is the box's footprint moved by 0.6 / tan(elevation)
    away from the sun; seen by a nadir camera at 1.5 m, the shadow mask holds the pixel of that point and no pixel
    far from it."""
    from stages.simulate.render import Occluder, cast_shadow

    scene = _flat_ground()
    width, height = 160, 120
    K = intrinsics(width, height, 69.0)
    T_cam = look_at([0, 0, 1.5], [0, 0, 0], up=(1, 0, 0))
    frame = render(scene, T_cam, K, width, height)
    el, az = np.radians(elevation), np.radians(azimuth)
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    box = np.eye(4)
    box[:3, 3] = [x, y, 0.6]
    shadow = cast_shadow(scene, frame, K, T_cam, sun, (Occluder(box, (0.1, 0.1, 0.01)),))
    centre = np.array([x, y, 0.6]) - sun / sun[2] * 0.6  # where the sun ray through the box centre meets z = 0
    uv = K @ (np.linalg.inv(T_cam)[:3, :3] @ centre + np.linalg.inv(T_cam)[:3, 3])
    u, v = uv[:2] / uv[2]
    if 3 <= u < width - 3 and 3 <= v < height - 3:
        assert shadow[int(round(v)), int(round(u))]
    rows, cols = np.nonzero(shadow)
    metres_per_px = 1.5 / K[0, 0]
    if rows.size:
        assert np.hypot(cols - u, rows - v).max() * metres_per_px < 0.15 + 0.01 + 0.02  # within the box's reach
    assert shadow.mean() < 0.2


def test_scene_geometry_shades_the_ground_and_shade_removes_the_direct_light():
    """A post shades the ground behind it; shade() with that mask keeps only the sky light there."""
    from stages.simulate.render import cast_shadow

    scene = _flat_ground(with_post=True)
    width, height = 160, 120
    K = intrinsics(width, height, 69.0)
    T_cam = look_at([0.3, 0, 1.5], [0.3, 0, 0], up=(1, 0, 0))
    frame = render(scene, T_cam, K, width, height)
    sun = np.array([-1.0, 0.0, 1.0]) / np.sqrt(2)  # 45 deg: the post's shadow falls 0.5 m towards +x
    shadow = cast_shadow(scene, frame, K, T_cam, sun)
    ground = (frame.depth > 1.4) & (frame.depth < 1.6)  # the soil, not the post's top
    assert shadow[ground].any() and shadow[ground].mean() < 0.1
    lit = shade(frame, sun, ambient=0.065, diffuse=1.08, occlusion=0.0)
    dark = shade(frame, sun, ambient=0.065, diffuse=1.08, occlusion=0.0, shadow=shadow)
    where = shadow & ground
    np.testing.assert_allclose(dark[where], 0.4 * 0.065, rtol=1e-5)
    assert np.all(dark[~shadow] == lit[~shadow])


@pytest.mark.parametrize(
    ("direction", "message"),
    [([0, 0, 0], "is not a direction"), ([1, 0, float("nan")], "is not a direction"), ([1, 0, -0.2], "horizon")],
)
def test_a_sun_direction_that_is_not_one_is_refused(direction, message):
    with pytest.raises(ValueError, match=message):
        ColourNoise.model_validate({"sun_direction": direction})
    with pytest.raises(ValueError, match="less than or equal to 1"):
        ColourNoise.model_validate({"cast_shadows": 1.5})
