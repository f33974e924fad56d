"""Vectorised mesh primitives the procedural scenes are built from (leaf sheets, tubes, blobs, boxes).

Each primitive family turns per-object parameter arrays into one ``[N, rows, cols, 3]`` vertex grid,
so a 10 m recording of a few hundred thousand triangles builds in about a second instead of minutes
of per-triangle Python. A :class:`Part` is the triangles of one family with per-triangle class,
albedo, instance and gloss; :func:`stages.simulate.scene.build_scene` concatenates the parts of a
scene. The field and glasshouse scenes (:mod:`stages.simulate.field`, :mod:`stages.simulate.glasshouse`)
share everything here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

Z_UP = np.array([0.0, 0.0, 1.0])


# ----------------------------------------------------------------------------------------------
# Parts and per-object parameters
# ----------------------------------------------------------------------------------------------


@dataclass
class Part:
    """Triangles of one primitive family, with local vertex indices."""

    vertices: np.ndarray
    triangles: np.ndarray
    cls: np.ndarray
    albedo: np.ndarray
    instance: np.ndarray
    gloss: np.ndarray


def make_part(
    vertices: np.ndarray, triangles: np.ndarray, cls: Any, albedo: np.ndarray, instance: Any, gloss: Any
) -> Part:
    """Broadcast per-object or scalar attributes to one value per triangle."""
    t = len(triangles)
    albedo = np.clip(np.broadcast_to(albedo, (t, 3)), 0.0, 1.0)
    return Part(
        vertices.reshape(-1, 3),
        triangles,
        np.broadcast_to(np.asarray(cls, np.uint8), (t,)),
        albedo,
        np.broadcast_to(np.asarray(instance, np.int32), (t,)),
        np.broadcast_to(np.asarray(gloss, np.float32), (t,)),
    )


def grid_faces(rows: int, cols: int, count: int) -> np.ndarray:
    """Triangles of ``count`` consecutive rows x cols vertex grids; triangle 2q and 2q+1 tile quad q."""
    r, c = np.divmod(np.arange((rows - 1) * (cols - 1)), cols - 1)
    a = r * cols + c
    quads = np.stack([np.stack([a, a + cols, a + 1], -1), np.stack([a + 1, a + cols, a + cols + 1], -1)], 1)
    one = quads.reshape(-1, 3)
    return (one[None] + (np.arange(count) * rows * cols)[:, None, None]).reshape(-1, 3)


def grid_params(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column position (0..1) of each triangle of one grid, to texture it procedurally."""
    r, c = np.divmod(np.arange((rows - 1) * (cols - 1)), cols - 1)
    r = np.repeat(r, 2) + 0.5
    c = np.repeat(c, 2) + 0.5
    return r / max(rows - 1, 1), c / max(cols - 1, 1)


def unit(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` scaled to unit length (zero rows stay zero instead of becoming NaN)."""
    scaled: np.ndarray = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    return scaled


def per_object(a: Any, n: int) -> np.ndarray:
    """A per-object parameter as an [n] float array (scalars broadcast)."""
    return np.broadcast_to(np.asarray(a, np.float64), (n,)).astype(np.float64)


def smooth_noise(shape: tuple[int, ...], sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian-filtered white noise scaled to unit std: the one texture/relief primitive used here."""
    f: np.ndarray = ndimage.gaussian_filter(rng.standard_normal(shape), sigma, mode="wrap")
    return f / max(float(f.std()), 1e-12)


def jitter(colours: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    """Multiplicative log-normal colour jitter, per row: brightness plus a little hue."""
    n = len(colours)
    return colours * np.exp(sigma * rng.standard_normal((n, 1)) + 0.35 * sigma * rng.standard_normal((n, 3)))


def pick(palette: list[list[float]], n: int, rng: np.random.Generator, sigma: float = 0.12) -> np.ndarray:
    """``n`` colours drawn from ``palette``, each jittered (see :func:`jitter`)."""
    return jitter(np.asarray(palette, np.float64)[rng.integers(0, len(palette), n)], rng, sigma)


def per_plant(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Expand per-plant counts to (plant index, rank within plant) per organ."""
    plant = np.repeat(np.arange(len(counts)), counts)
    rank = np.arange(len(plant)) - np.repeat(np.cumsum(counts) - counts, counts)
    return plant, rank


# ----------------------------------------------------------------------------------------------
# Primitive families
# ----------------------------------------------------------------------------------------------


@dataclass
class Sheets:
    """Bent, tapered sheets (leaves, grass blades, tape): vertices plus each triangle's (s, t)."""

    vertices: np.ndarray  # [N, na, nc, 3]
    triangles: np.ndarray
    s: np.ndarray  # [N, T1] position along the sheet, 0 at the base
    t: np.ndarray  # [N, T1] position across, -1..1


def sheets(
    base: np.ndarray,
    fwd: np.ndarray,
    up: np.ndarray,
    length: Any,
    width: Any,
    *,
    elevation: Any = 0.0,
    curl: Any = 0.0,
    fold: Any = 0.0,
    twist: Any = 0.0,
    wave: Any = 0.0,
    wave_freq: Any = 3.0,
    profile: tuple[Any, Any] = (0.5, 0.5),
    petiole: Any = 0.0,
    n_along: int = 9,
    n_across: int = 5,
    rng: np.random.Generator | None = None,
) -> Sheets:
    """Sheets whose midrib is an arc in the (fwd, up) plane and whose half-width follows a beta-like
    profile ``u^a (1-u)^b`` (a = b = 0.5: ellipse; small a: grass blade; a = b = 0: tape).

    Why arcs: a leaf that starts at ``elevation`` and bends down by ``curl`` radians over its length
    gives the self-shadowing, foreshortened look of real rosettes from a nadir camera, which flat
    ellipses do not. ``fold`` lifts the edges (V-shaped midrib), ``wave`` crinkles them, ``twist``
    rotates the cross-section along the midrib (grass blades, hanging tape).
    """
    n = len(base)
    fwd, up = unit(fwd), unit(up)
    side0 = unit(np.cross(up, fwd))
    length, width = per_object(length, n), per_object(width, n)
    elevation, curl, fold = per_object(elevation, n), per_object(curl, n), per_object(fold, n)
    twist, wave, wave_freq, petiole = (
        per_object(twist, n),
        per_object(wave, n),
        per_object(wave_freq, n),
        per_object(petiole, n),
    )
    pa, pb = per_object(profile[0], n), per_object(profile[1], n)

    s = np.linspace(0.0, 1.0, n_along)
    alpha = elevation[:, None] - curl[:, None] * s[None]  # [N, na] midrib angle above fwd
    a_mid = 0.5 * (alpha[:, 1:] + alpha[:, :-1])
    ds = (length / (n_along - 1))[:, None]
    r = np.concatenate([np.zeros((n, 1)), np.cumsum(np.cos(a_mid) * ds, 1)], 1)
    h = np.concatenate([np.zeros((n, 1)), np.cumsum(np.sin(a_mid) * ds, 1)], 1)
    normal0 = -np.sin(alpha)[..., None] * fwd[:, None] + np.cos(alpha)[..., None] * up[:, None]
    tau = (twist[:, None] * s[None])[..., None]
    side = np.cos(tau) * side0[:, None] + np.sin(tau) * normal0
    normal = -np.sin(tau) * side0[:, None] + np.cos(tau) * normal0

    u = np.clip((s[None] - petiole[:, None]) / np.maximum(1.0 - petiole[:, None], 1e-6), 0.0, 1.0)
    peak_u = np.where(pa + pb > 0, pa / np.maximum(pa + pb, 1e-9), 0.5)
    peak = peak_u**pa * (1 - peak_u) ** pb
    prof = (u ** pa[:, None]) * ((1 - u) ** pb[:, None]) / peak[:, None]
    half = 0.5 * width[:, None] * prof
    half = np.where(s[None] < petiole[:, None], 0.0015, half)
    half = np.maximum(half, 3e-4)  # no zero-area tips: they would give NaN normals

    t = np.linspace(-1.0, 1.0, n_across)
    across = half[..., None] * t  # [N, na, nc]
    lift = fold[:, None, None] * np.abs(across)
    if np.any(wave):
        phase = (rng.uniform(0, 2 * np.pi, n) if rng is not None else np.zeros(n))[:, None]
        ripple = np.sin(2 * np.pi * wave_freq[:, None] * s[None] + phase)
        lift = lift + (wave[:, None] * half * ripple)[..., None] * np.abs(t)
    centre = base[:, None] + r[..., None] * fwd[:, None] + h[..., None] * up[:, None]  # [N, na, 3]
    verts = centre[:, :, None] + across[..., None] * side[:, :, None] + lift[..., None] * normal[:, :, None]

    rs, cs = grid_params(n_along, n_across)
    return Sheets(
        verts,
        grid_faces(n_along, n_across, n),
        np.broadcast_to(rs, (n, len(rs))),
        np.broadcast_to(cs * 2 - 1, (n, len(cs))),
    )


def tubes(path: np.ndarray, radius: Any, n_seg: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Open tubes around polylines [N, M, 3] (stems, strings, rails, stalks, rings)."""
    n, m, _ = path.shape
    radius = (
        np.broadcast_to(np.asarray(radius, np.float64), (n, m))
        if np.ndim(radius) != 1
        else np.broadcast_to(np.asarray(radius, np.float64)[:, None], (n, m))
    )
    tangent = unit(np.gradient(path, axis=1))
    mean_t = unit(tangent.mean(1))
    ref = np.where(np.abs(mean_t @ Z_UP)[:, None] < 0.9, Z_UP, np.array([1.0, 0.0, 0.0]))
    n1 = unit(np.cross(tangent, ref[:, None]))
    n2 = np.cross(tangent, n1)
    phi = np.linspace(0.0, 2 * np.pi, n_seg + 1)
    ring = np.cos(phi)[:, None] * n1[:, :, None] + np.sin(phi)[:, None] * n2[:, :, None]  # [N, M, S+1, 3]
    verts = path[:, :, None] + radius[:, :, None, None] * ring
    return verts, grid_faces(m, n_seg + 1, n)


def sphere_grid(n_theta: int, n_phi: int) -> tuple[np.ndarray, np.ndarray]:
    """Polar and azimuth angle of each vertex of a closed-seam sphere grid (blobs, stones, fruit)."""
    theta = np.linspace(0.0, np.pi, n_theta)[:, None]
    phi = np.linspace(0.0, 2 * np.pi, n_phi + 1)[None]
    return np.broadcast_to(theta, (n_theta, n_phi + 1)), np.broadcast_to(phi, (n_theta, n_phi + 1))


def place(local: np.ndarray, centre: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Object-local vertex grids [N, ..., 3] to world with per-object rotation [N, 3, 3] and centre."""
    n = len(local)
    flat = local.reshape(n, -1, 3)
    world: np.ndarray = np.einsum("nij,nkj->nki", rotation, flat) + centre[:, None]
    return world.reshape(local.shape)


def rotations(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices [N, 3, 3] from rotation vectors [N, 3] (scipy, not hand-written quaternions)."""
    from scipy.spatial.transform import Rotation

    matrices: np.ndarray = Rotation.from_rotvec(rotvec).as_matrix()
    return matrices


def boxes(centre: np.ndarray, rotation: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed boxes (12 triangles each): slabs, gutters, clips, labels."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    faces = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    local = corners[None] * half[:, None]
    n = len(centre)
    return place(local, centre, rotation), (faces[None] + 8 * np.arange(n)[:, None, None]).reshape(-1, 3)


def horizontal_frames(
    n: int, rng: np.random.Generator, azimuth: np.ndarray | None = None, roll_std: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(fwd, up) pairs: fwd horizontal at ``azimuth``, up = world z rolled about fwd by N(0, roll_std)."""
    az = rng.uniform(0, 2 * np.pi, n) if azimuth is None else azimuth
    fwd = np.stack([np.cos(az), np.sin(az), np.zeros(n)], -1)
    side = np.stack([-np.sin(az), np.cos(az), np.zeros(n)], -1)
    roll = roll_std * rng.standard_normal(n) if roll_std else np.zeros(n)
    up = np.cos(roll)[:, None] * Z_UP + np.sin(roll)[:, None] * side
    return fwd, up


def leaf_texture(
    colour: np.ndarray,
    sh: Sheets,
    rng: np.random.Generator,
    *,
    midrib: float = 1.15,
    petiole: Any = 0.0,
    petiole_colour: np.ndarray | None = None,
    tip: float = 0.0,
    grain: float = 0.06,
) -> np.ndarray:
    """Per-triangle leaf albedo: a paler midrib and petiole, optional lighter tip, fine grain.

    Why texture at all: photometric odometry and the segmentation nets both need intra-leaf contrast;
    uniformly coloured leaves would be unrealistically easy to segment and impossible to track.
    """
    n, t1 = sh.s.shape
    shade = np.where(np.abs(sh.t) < 0.3, midrib, 1.0) * (1.0 + tip * sh.s**2)
    shade = shade * np.exp(grain * rng.standard_normal((n, t1)))
    alb = colour[:, None, :] * shade[..., None]
    if petiole_colour is not None:
        is_pet = sh.s < per_object(petiole, n)[:, None]
        alb = np.where(is_pet[..., None], petiole_colour[:, None, :], alb)
    return alb.reshape(-1, 3)


def sheet_part(sh: Sheets, cls: int, albedo: np.ndarray, instance: np.ndarray, gloss: Any) -> Part:
    """A part of sheets; per-sheet instance ids and gloss are repeated for each of its triangles."""
    n, t1 = sh.s.shape
    inst = np.repeat(np.asarray(instance, np.int32), t1) if np.ndim(instance) else instance
    g = np.repeat(np.asarray(gloss, np.float32), t1) if np.ndim(gloss) else gloss
    return make_part(sh.vertices, sh.triangles, cls, albedo, inst, g)
