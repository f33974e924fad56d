"""Ray-cast rendering of a :class:`~stages.simulate.scene.Scene` into exact per-pixel ground truth.

Why our own pinhole rays rather than ``RaycastingScene.create_rays_pinhole``: Open3D puts pixel
centres at ``u + 0.5`` while the project's convention (docs/architecture.md, Geometry conventions) puts them at integer
coordinates; a half-pixel shift would silently bias every registration and depth check downstream.
Our ray directions are ``R_world_camera @ K^-1 [u, v, 1]``, whose camera-frame z component is 1, so
Embree's ``t_hit`` (measured in units of the direction's length) *is* the z-depth — no per-pixel
division, and exact consistency with ``u = fx X / Z + cx``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import cast

import numpy as np
from numpy.typing import ArrayLike

from stages.simulate.scene import Scene


@dataclass
class RenderedFrame:
    """Noise-free per-pixel ground truth of one camera frame (row-major, ``[H, W, ...]``).

    ``normal`` is the shading normal (vertex normals interpolated across the triangle unless the
    render asked for flat normals), turned towards the camera since leaves are two-sided.
    """

    depth: np.ndarray  # [H, W] float32, metres along the optical axis, 0 = the ray hit nothing
    label: np.ndarray  # [H, W] uint8 class ids, 0 where nothing was hit
    albedo: np.ndarray  # [H, W, 3] float32 linear RGB, 0 where nothing was hit
    normal: np.ndarray  # [H, W, 3] float32 unit world normals facing the camera, 0 where nothing was hit
    instance: np.ndarray  # [H, W] int32 plant/object id, -1 for background and where nothing was hit
    gloss: np.ndarray | None = None  # [H, W] float32, for the specular term of :func:`shade`
    view_dir: np.ndarray | None = None  # [H, W, 3] float32 unit world ray directions (camera -> scene)


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_camera of an optical frame (z forward, x right, y down) at ``eye`` looking at ``target``.

    ``up`` is the world direction that should appear at the top of the image (for a nadir camera pass
    the driving direction, e.g. +x, so that the image's top is the robot's front).
    """
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: 'up' is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


@lru_cache(maxsize=8)
def _camera_directions(k_bytes: bytes, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """K^-1 [u, v, 1] for every pixel centre (u, v integer) as [H*W, 3], and the same normalised.

    Cached: it only depends on K and the image size, and it is the costliest part of making rays.
    """
    K = np.frombuffer(k_bytes, np.float64).reshape(3, 3)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], -1)
    Kinv = np.linalg.inv(K)
    d = cast(np.ndarray, sum(pix[:, k : k + 1] * Kinv[:, k] for k in range(3)))  # sum of arrays: an array
    d /= d[:, 2:3]  # exact unit z even for a K with rounding noise
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    d, unit = d.astype(np.float32), unit.astype(np.float32)
    for a in (d, unit):
        a.setflags(write=False)
    return d, unit


def camera_rays(K: np.ndarray, T_world_camera: np.ndarray, width: int, height: int) -> np.ndarray:
    """[H, W, 6] float32 Embree rays (origin, direction) with direction's camera-frame z equal to 1."""
    K, T = _check_camera(K, T_world_camera)
    d_cam, _ = _camera_directions(K.tobytes(), int(width), int(height))
    rays = np.empty((height * width, 6), np.float32)
    rays[:, :3] = T[:3, 3]
    rays[:, 3:] = _rotate(T[:3, :3], d_cam)
    return rays.reshape(height, width, 6)


def _rotate(R: np.ndarray, points: np.ndarray) -> np.ndarray:
    """R @ p for [N, 3] float32 points. cv2.transform rather than ``@``: BLAS threads spin badly on
    [N, 3] x [3, 3] products when the cores are busy (seen: 2 ms -> 120 ms of CPU time)."""
    import cv2

    return cv2.transform(points.reshape(-1, 1, 3), R.astype(np.float32)).reshape(-1, 3)


def _check_camera(K: np.ndarray, T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    K = np.ascontiguousarray(K, np.float64)
    T = np.asarray(T_world_camera, np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"K must be 3x3 and T_world_camera 4x4, got {K.shape} and {T.shape}")
    if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
        raise ValueError("T_world_camera's rotation is not orthonormal")
    return K, T


@dataclass
class _Lookup:
    """Per-triangle attributes with one sentinel row appended, so a miss is just index T.

    ``smooth`` holds the vertex normals of each triangle as nine separate columns (n0, n1 - n0,
    n2 - n0; x, y, z each): the shading normal at barycentric (u, v) is n0 + u (n1 - n0) +
    v (n2 - n0). Column-wise 1-D gathers and arithmetic are ~3x faster than row gathers of a
    [T, 9] table followed by broadcasting.
    """

    cls: np.ndarray
    albedo: np.ndarray
    instance: np.ndarray
    gloss: np.ndarray
    smooth: np.ndarray  # [9, T + 1] float32


def _lookup(scene: Scene) -> _Lookup:
    return scene.derived("render_lookup", lambda: _build_lookup(scene))


_CREASE_COS = np.cos(np.radians(35.0))  # sharper than this stays a hard edge (box corners, coarse rings)


def _build_lookup(scene: Scene) -> _Lookup:
    assert scene.triangle_gloss is not None  # Scene.__post_init__ fills it in
    vn = _vertex_normals(scene.vertices, scene.triangles)
    face = _face_normals(scene.vertices, scene.triangles)
    corners = []
    for k in range(3):
        n_k = vn[scene.triangles[:, k]]
        crease = np.abs((n_k * face).sum(1)) < _CREASE_COS
        corners.append(np.where(crease[:, None], face, n_k))
    n0, n1, n2 = corners
    smooth = np.vstack([np.hstack([n0, n1 - n0, n2 - n0]), np.zeros((1, 9), np.float32)]).T
    return _Lookup(
        np.append(scene.triangle_class, np.uint8(0)),
        np.vstack([scene.triangle_albedo, np.zeros((1, 3), np.float32)]),
        np.append(scene.triangle_instance, np.int32(-1)),
        np.append(scene.triangle_gloss, np.float32(0)),
        np.ascontiguousarray(smooth, np.float32),
    )


def _vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (our meshes have consistent winding per object, so they
    average instead of cancelling); isolated or degenerate vertices get +z."""
    v = vertices.astype(np.float64)
    face = np.cross(v[triangles[:, 1]] - v[triangles[:, 0]], v[triangles[:, 2]] - v[triangles[:, 0]])
    idx = triangles.ravel()
    acc = np.stack([np.bincount(idx, np.repeat(face[:, k], 3), minlength=len(v)) for k in range(3)], -1)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    out = np.where(norm > 1e-15, acc / np.maximum(norm, 1e-300), [0.0, 0.0, 1.0])
    return out.astype(np.float32)


def _face_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    v = vertices.astype(np.float64)
    face = np.cross(v[triangles[:, 1]] - v[triangles[:, 0]], v[triangles[:, 2]] - v[triangles[:, 0]])
    norm = np.linalg.norm(face, axis=1, keepdims=True)
    return np.where(norm > 1e-15, face / np.maximum(norm, 1e-300), [0.0, 0.0, 1.0]).astype(np.float32)


def render(
    scene: Scene,
    T_world_camera: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    nthreads: int = 0,
    smooth_normals: bool = True,
) -> RenderedFrame:
    """Cast one ray per pixel centre and gather the hit triangle's attributes.

    ``nthreads`` = 0 lets Embree use every core; pass 1 inside a process pool that already keeps
    every core busy with one recording per worker. ``smooth_normals`` interpolates vertex normals
    (Phong shading) so that curved leaves and glossy fruit do not show their facets; depth, labels
    and ids are exact either way.
    """
    import open3d as o3d

    K, T = _check_camera(K, T_world_camera)
    rays = camera_rays(K, T, width, height)
    hit = scene.raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=nthreads)
    t_hit = hit["t_hit"].numpy().reshape(-1)
    valid = np.isfinite(t_hit)
    prim = np.where(valid, hit["primitive_ids"].numpy().reshape(-1), np.uint32(scene.num_triangles))
    lk = _lookup(scene)
    _, unit_cam = _camera_directions(K.tobytes(), int(width), int(height))
    view = _rotate(T[:3, :3], unit_cam)

    geometric = hit["primitive_normals"].numpy().reshape(-1, 3)
    sign = np.where(_rowdot(geometric, view) > 0, np.float32(-1), np.float32(1))[:, None]
    geometric = geometric * sign  # the side of a (two-sided) triangle that the camera sees
    if smooth_normals:
        normal = _interpolate_normals(lk.smooth, prim, hit["primitive_uvs"].numpy().reshape(-1, 2))
        normal *= sign
        # near silhouettes an interpolated normal can tip away from the camera: keep the true one
        away = _rowdot(normal, view) > 0
        normal[away] = geometric[away]
    else:
        normal = geometric
    normal[~valid] = 0.0

    hw = (height, width)
    return RenderedFrame(
        depth=np.where(valid, t_hit, np.float32(0)).reshape(hw),
        label=np.take(lk.cls, prim).reshape(hw),
        albedo=np.take(lk.albedo, prim, axis=0).reshape(*hw, 3),
        normal=normal.reshape(*hw, 3),
        instance=np.take(lk.instance, prim).reshape(hw),
        gloss=np.take(lk.gloss, prim).reshape(hw),
        view_dir=view.reshape(*hw, 3),
    )


@dataclass(frozen=True)
class Occluder:
    """A box that casts shadows but is not seen (the robot's body above the camera): ``T_world_box`` places its
    centre and axes, ``half_extents`` its half sizes along them, in metres."""

    T_world_box: np.ndarray
    half_extents: tuple[float, float, float]

    def blocks(self, points: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Which rays ``points + s direction`` (s > 0) cross the box."""
        return _ray_hits_box(points, direction, self)


@dataclass(frozen=True)
class CylinderOccluder:
    """A cylinder that casts shadows but is not ray-cast for the camera (the robot's wheel: the camera sees it
    through :func:`stages.simulate.nuisances.wheel`): its axis is the local y axis of ``T_world_cylinder``."""

    T_world_cylinder: np.ndarray
    radius: float
    half_length: float

    def blocks(self, points: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Which rays ``points + s direction`` (s > 0) cross the cylinder: the intersection of the ray's interval
        inside the infinite cylinder (a quadratic in s) with its interval between the two end caps (a slab)."""
        R, t = self.T_world_cylinder[:3, :3], self.T_world_cylinder[:3, 3]
        o = (points.astype(np.float64) - t) @ R
        d = R.T @ np.asarray(direction, np.float64)
        a = d[0] ** 2 + d[2] ** 2
        if a < 1e-12:  # along the axis: inside the disc or never
            inside = o[:, 0] ** 2 + o[:, 2] ** 2 <= self.radius**2
            return np.asarray(inside & ((o[:, 1] - self.half_length) * d[1] < 0))
        b = 2 * (o[:, 0] * d[0] + o[:, 2] * d[2])
        c = o[:, 0] ** 2 + o[:, 2] ** 2 - self.radius**2
        disc = b * b - 4 * a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        s_in, s_out = (-b - root) / (2 * a), (-b + root) / (2 * a)
        if abs(d[1]) > 1e-12:
            c1, c2 = (-self.half_length - o[:, 1]) / d[1], (self.half_length - o[:, 1]) / d[1]
            s_in, s_out = np.maximum(s_in, np.minimum(c1, c2)), np.minimum(s_out, np.maximum(c1, c2))
        else:
            s_out = np.where(np.abs(o[:, 1]) <= self.half_length, s_out, -np.inf)
        return np.asarray((disc >= 0) & (s_out >= np.maximum(s_in, 0.0)) & (s_out > 0))


def cast_shadow(
    scene: Scene,
    frame: RenderedFrame,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    towards_sun: np.ndarray,
    occluders: tuple[Occluder | CylinderOccluder, ...] = (),
    nthreads: int = 0,
) -> np.ndarray:
    """[H, W] bool: the pixel's surface point cannot see the sun (a plant, the ground or an occluder is in the way).

    One secondary Embree ray per hit pixel, from the point (lifted 2 mm towards the sun, so a surface does not
    shadow itself) along ``towards_sun``; occluders are tested analytically (``blocks``). Pixels that hit nothing
    are never shadowed.
    """
    import open3d as o3d

    K, T = _check_camera(K, T_world_camera)
    height, width = frame.depth.shape
    sun = np.asarray(towards_sun, np.float64)
    sun = (sun / np.linalg.norm(sun)).astype(np.float32)
    depth = frame.depth.reshape(-1)
    hit = depth > 0
    directions, _ = _camera_directions(K.tobytes(), int(width), int(height))
    points = _rotate(T[:3, :3], directions[hit] * depth[hit, None]) + T[:3, 3].astype(np.float32)
    points += np.float32(0.002) * sun
    rays = np.concatenate([points, np.broadcast_to(sun, points.shape)], axis=1).astype(np.float32)
    blocked = np.isfinite(
        scene.raycaster.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays)), nthreads=nthreads)[
            "t_hit"
        ].numpy()
    )
    for box in occluders:
        blocked |= box.blocks(points, sun)
    shadow = np.zeros(height * width, bool)
    shadow[hit] = blocked
    return shadow.reshape(height, width)


def _ray_hits_box(points: np.ndarray, direction: np.ndarray, box: Occluder) -> np.ndarray:
    """Slab test of rays ``points + s direction`` (s > 0) against an oriented box. Every ray shares the direction
    (the sun's), so each axis is one pair of 1-D operations whose entry and exit sides are known from its sign."""
    R, t = box.T_world_box[:3, :3], box.T_world_box[:3, 3]
    origin = (points.astype(np.float64) - t) @ R  # into the box frame
    d = R.T @ np.asarray(direction, np.float64)
    half = np.asarray(box.half_extents, np.float64)
    n = len(origin)
    t_near = np.full(n, -np.inf)
    t_far = np.full(n, np.inf)
    for axis in range(3):
        o = origin[:, axis]
        if abs(d[axis]) <= 1e-12:  # parallel to this slab: inside it for any s, or never
            outside = np.abs(o) > half[axis]
            t_near[outside] = np.inf
            t_far[outside] = -np.inf
            continue
        inv = 1.0 / d[axis]
        low, high = (-half[axis] - o) * inv, (half[axis] - o) * inv
        enter, leave = (low, high) if inv > 0 else (high, low)
        np.maximum(t_near, enter, out=t_near)
        np.minimum(t_far, leave, out=t_far)
    return np.asarray((t_far >= np.maximum(t_near, 0.0)) & (t_far > 0))


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of two [N, 3] arrays (faster than einsum for three columns)."""
    dot: np.ndarray = a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]
    return dot


def _interpolate_normals(smooth: np.ndarray, prim: np.ndarray, uv: np.ndarray) -> np.ndarray:
    u, v = np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1])
    comps = []
    for c in range(3):
        n_c = np.take(smooth[c], prim)
        n_c += u * np.take(smooth[3 + c], prim)
        n_c += v * np.take(smooth[6 + c], prim)
        comps.append(n_c)
    inv = 1.0 / np.maximum(np.sqrt(comps[0] ** 2 + comps[1] ** 2 + comps[2] ** 2), np.float32(1e-6))
    return np.stack([c * inv for c in comps], axis=1)


def shade(
    frame: RenderedFrame,
    light_dir_world: np.ndarray,
    ambient: float = 0.35,
    rng: np.random.Generator | None = None,
    *,
    diffuse: float = 0.65,
    specular: float = 0.6,
    shininess: float = 40.0,
    occlusion: float = 0.5,
    shadow: np.ndarray | None = None,
) -> np.ndarray:
    """Linear radiance [H, W, 3] float32: Lambert plus sky light, Blinn-Phong glints, cheap occlusion.

    ``light_dir_world`` points *towards* the light. Glints on waxy leaves and glossy fruit matter: in
    the real data they are the strongest non-colour cue (and confuser) for fruit. The occlusion term
    darkens pixels that lie behind their neighbourhood (soil between leaves, the inside of the
    canopy), standing in for the shadows and inter-reflections a ray tracer would give, at the cost
    of two box blurs instead of a second ray cast. With ``rng``, the light direction and strength
    wobble a little (haze, passing thin cloud); leave it None for a fixed light. ``shadow`` ([H, W] bool, from
    :func:`cast_shadow`) removes the direct light (diffuse and glints) where the sun is blocked.
    """
    import cv2

    light = np.asarray(light_dir_world, np.float64)
    light = light / np.linalg.norm(light)
    strength = 1.0
    if rng is not None:
        light = light + 0.03 * rng.standard_normal(3)
        light /= np.linalg.norm(light)
        strength = float(np.exp(0.03 * rng.standard_normal()))
    l32 = light.astype(np.float32)[None]
    n_dot_l = np.maximum(cv2.transform(frame.normal, l32), 0.0)
    if shadow is not None:
        n_dot_l[shadow] = 0.0  # the glint below is zero wherever n.l is
    light_in = _occlusion(frame.depth, occlusion)
    light_in *= np.float32(ambient)
    light_in += np.float32(diffuse * strength) * n_dot_l
    radiance: np.ndarray = frame.albedo * cv2.merge([light_in, light_in, light_in])
    if specular > 0 and frame.gloss is not None and frame.view_dir is not None:
        glint = _glint(frame, l32, n_dot_l, shininess)
        glint *= np.float32(specular * strength)
        radiance += cv2.merge([glint, glint, glint])
    return radiance


def _glint(frame: RenderedFrame, l32: np.ndarray, n_dot_l: np.ndarray, shininess: float) -> np.ndarray:
    """gloss * max(0, n.h)^shininess with h the half vector of light and view, without forming h:
    n.h = (n.l - n.v) / |l - v| and |l - v|^2 = 2 - 2 l.v."""
    import cv2

    view, gloss = frame.view_dir, frame.gloss
    assert view is not None and gloss is not None  # shade() calls this only when both were rendered
    n_dot_v = np.einsum("hwc,hwc->hw", frame.normal, view)
    l_dot_v = cv2.transform(view, l32)
    n_dot_h = (n_dot_l - n_dot_v) / np.sqrt(np.maximum(2.0 - 2.0 * l_dot_v, 1e-6))
    glint: np.ndarray = cv2.pow(np.clip(n_dot_h, 0.0, 1.0), shininess)
    glint *= gloss
    glint[n_dot_l <= 0] = 0.0
    return glint


def _occlusion(depth: np.ndarray, amount: float) -> np.ndarray:
    """Sky visibility in [exp(-2 amount), 1]: exp(-amount * how far (<= 10 cm) a pixel lies behind
    its neighbourhood's mean depth / 5 cm)."""
    if amount <= 0:
        return np.ones_like(depth)
    import cv2

    valid = (depth > 0).astype(np.float32)
    k = max(3, int(round(depth.shape[1] / 40)) | 1)
    mean = cv2.blur(depth, (k, k)) / np.maximum(cv2.blur(valid, (k, k)), np.float32(1e-6))
    behind = np.clip(depth - mean, 0.0, np.float32(0.1))  # saturate: a 1 m gap is not 20x darker
    behind *= np.float32(-amount / 0.05)
    return cv2.exp(behind)


def reproject_depth(
    depth: np.ndarray, albedo: np.ndarray, K: np.ndarray, T_new_old: np.ndarray, iterations: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Depth and albedo of a rendered frame as a camera moved by ``T_new_old`` sees them.

    What a depth image taken a few ms before or after the colour image shows (``SyncError``), without a
    second ray cast (which would cost ~40 % of a frame): a backward warp. For each new pixel q the old
    pixel it comes from is found by fixed-point iteration (start from the old depth at q itself, then
    from the depth found there), which is exact for the millimetre, few-pixel motions of a sync
    offset except within a pixel or two of occlusion edges. The value kept is the *exact* rendered
    surface point of the nearest old pixel, re-expressed in the new frame (nearest-neighbour, so an
    edge never blends foreground and background). Pixels that see nothing stay 0.
    """
    import cv2

    h, w = depth.shape
    K, T = _check_camera(K, T_new_old)
    d_cam, _ = _camera_directions(K.tobytes(), int(w), int(h))
    T_old_new = np.linalg.inv(T)
    f32 = np.float32
    fx, fy, cx, cy = f32(K[0, 0]), f32(K[1, 1]), f32(K[0, 2]), f32(K[1, 2])
    # p_old = z R d + t for a new-frame pixel ray d at new depth z: precompute R d once
    rx, ry, rz = cv2.split(_rotate(T_old_new[:3, :3], d_cam).reshape(h, w, 3))
    tx, ty, tz = (f32(v) for v in T_old_new[:3, 3])
    r2, t2 = T[2, :3].astype(np.float32), f32(T[2, 3])
    z_old = np.ascontiguousarray(depth, np.float32)
    coarse = z_old[::8, ::8]
    has = coarse[coarse > 0]
    fallback = f32(np.median(has)) if has.size else f32(1.0)  # where to look from pixels that see nothing
    guess = np.where(z_old > 0, z_old, fallback)
    map_u = map_v = z_new = None
    for _ in range(max(int(iterations), 1)):
        inv_z = 1.0 / np.maximum(guess * rz + tz, f32(1e-6))
        map_u = np.rint((guess * rx + tx) * inv_z * fx + cx)
        map_v = np.rint((guess * ry + ty) * inv_z * fy + cy)
        sampled = cv2.remap(z_old, map_u, map_v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        # the sampled old pixel's exact surface point, s (x', y', 1), re-expressed in the new frame: its z
        z_new = sampled * (r2[0] * (map_u - cx) / fx + r2[1] * (map_v - cy) / fy + r2[2]) + t2
        z_new[sampled <= 0] = 0
        guess = np.where(z_new > 0, z_new, fallback)
    assert map_u is not None and map_v is not None and z_new is not None  # the loop ran at least once
    new_albedo = cv2.remap(
        np.ascontiguousarray(albedo, np.float32),
        map_u,
        map_v,
        cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    return np.maximum(z_new, f32(0)), new_albedo
