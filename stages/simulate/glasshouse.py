"""The BUP20-like glasshouse pepper row: floor, pipe rails, slabs, stems, leaves, fruit, clutter, next row.

:func:`glasshouse_parts` draws everything from one rng in a fixed order: the order is part of the
seed's meaning, so reordering the calls changes every recording.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.simulate.config import SceneParams
from stages.simulate.primitives import (
    Z_UP,
    Part,
    boxes,
    grid_faces,
    horizontal_frames,
    leaf_texture,
    make_part,
    per_plant,
    pick,
    place,
    rotations,
    sheet_part,
    sheets,
    smooth_noise,
    sphere_grid,
    tubes,
    unit,
)

_ROW_Y = 0.62  # stems of the observed row; leaves spread over about y in [0.45, 0.8]
_NEXT_ROW_Y = 1.6  # the next row / back wall seen through gaps in the foliage
_LEAF = [[0.04, 0.13, 0.03], [0.05, 0.15, 0.035], [0.035, 0.11, 0.025], [0.065, 0.17, 0.04], [0.05, 0.14, 0.04]]
_FRUIT = {  # linear-RGB albedo by ripeness; green fruit deliberately sits inside the leaf palette
    "green": [[0.04, 0.14, 0.025], [0.06, 0.17, 0.035], [0.035, 0.12, 0.02]],
    "yellow": [[0.62, 0.42, 0.02], [0.7, 0.5, 0.03]],
    "orange": [[0.62, 0.2, 0.01]],
    "red": [[0.42, 0.03, 0.02], [0.33, 0.02, 0.02], [0.5, 0.05, 0.03]],
}


@dataclass
class _Stems:
    path: np.ndarray  # [S, M, 3]
    plant: np.ndarray  # [S] plant id
    top: np.ndarray  # [S] z of the top


def glasshouse_parts(params: SceneParams, length_m: float, rng: np.random.Generator) -> list[Part]:
    parts = [_floor(length_m, rng), _rails(length_m), _growing_media(length_m, rng)]
    stems = _pepper_stems(length_m, rng)
    parts.append(_stem_part(stems))
    parts.append(_pepper_leaves(stems, rng))
    fruit_parts, _ = _peppers(params, stems, rng, first_id=int(stems.plant.max()) + 1 if len(stems.plant) else 0)
    parts += fruit_parts
    parts += _clutter(params, length_m, stems, rng)
    parts += _next_row(params, length_m, rng)
    return parts


def _floor(length_m: float, rng: np.random.Generator) -> Part:
    """White plastic floor film with wrinkles (visible when the trolley looks down or far)."""
    cell = 0.05
    nx, ny = int(np.ceil((length_m + 2) / cell)) + 1, int(np.ceil(2.8 / cell)) + 1
    X, Y = np.meshgrid(-1 + cell * np.arange(nx), -0.6 + cell * np.arange(ny), indexing="ij")
    Z = 0.006 * smooth_noise((nx, ny), 2.0, rng)
    faces = grid_faces(nx, ny, 1)
    alb = np.array([0.55, 0.55, 0.52]) * np.exp(0.06 * rng.standard_normal((len(faces), 1)))
    return make_part(np.stack([X, Y, Z], -1), faces, 0, alb, -1, 0.3)


def _rails(length_m: float) -> Part:
    """Two heating pipes (51 mm) the trolley runs on, near y = 0."""
    x = np.linspace(-1.0, length_m + 1.0, 2)
    paths = np.stack([np.stack([x, np.full(2, y), np.full(2, 0.09)], -1) for y in (-0.22, 0.22)])
    v, f = tubes(paths, 0.0255, 16)
    return make_part(v, f, 0, np.array([0.4, 0.4, 0.42]), -1, 0.6)


def _pepper_stems(length_m: float, rng: np.random.Generator) -> _Stems:
    """Plants every 0.35-0.5 m, trained as 1-3 leaning stems (V-system) from a slab at z = 0.3 m."""
    xs = np.cumsum(rng.uniform(0.35, 0.5, int((length_m + 2.0) / 0.35) + 2)) - 1.0
    xs = xs[xs < length_m + 1.0]
    n_stems = rng.choice([1, 2, 3], len(xs), p=[0.2, 0.7, 0.1])
    plant, rank = per_plant(n_stems)
    s = len(plant)
    m = 16
    top = rng.uniform(1.4, 2.0, s)
    z = 0.3 + np.linspace(0, 1, m)[None] * (top - 0.3)[:, None]
    lean_x = np.where(rank % 2 == 0, 1, -1) * rng.uniform(0.02, 0.12, s) * (n_stems[plant] > 1)
    lean_y = 0.03 * rng.standard_normal(s)
    wander = np.cumsum(0.006 * rng.standard_normal((s, m, 2)), 1)
    x = xs[plant][:, None] + lean_x[:, None] * (z - 0.3) + wander[..., 0]
    y = _ROW_Y + 0.015 * rng.standard_normal(s)[:, None] + lean_y[:, None] * (z - 0.3) + wander[..., 1]
    return _Stems(np.stack([x, y, z], -1), plant, top)


def _stem_part(stems: _Stems) -> Part:
    m = stems.path.shape[1]
    radius = np.linspace(0.008, 0.004, m)[None].repeat(len(stems.plant), 0)
    v, f = tubes(stems.path, radius, 8)
    t1 = len(f) // len(stems.plant)
    return make_part(v, f, 0, np.array([0.1, 0.2, 0.06]), np.repeat(stems.plant, t1), 0.1)


def _on_stem(stems: _Stems, stem: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Points on given stems at given heights (linear interpolation along the polyline)."""
    p = stems.path[stem]
    z0, z1 = p[:, 0, 2], p[:, -1, 2]
    f = np.clip((z - z0) / (z1 - z0), 0, 1) * (p.shape[1] - 1)
    i = np.minimum(f.astype(int), p.shape[1] - 2)
    w = (f - i)[:, None]
    idx = np.arange(len(stem))
    points: np.ndarray = p[idx, i] * (1 - w) + p[idx, i + 1] * w
    return points


def _pepper_leaves(stems: _Stems, rng: np.random.Generator) -> Part:
    """A dense canopy: ovate, drooping, rolled leaves every ~2 cm of stem, many on short side shoots
    (bases up to ~6 cm from the stem), so the near row hides most of what lies behind it."""
    counts = np.maximum(((stems.top - 0.35) / rng.uniform(0.01, 0.014, len(stems.top))).astype(int), 1)
    stem, _ = per_plant(counts)
    n = len(stem)
    z = rng.uniform(0.35, stems.top[stem] - 0.02)
    fwd, up = horizontal_frames(n, rng, roll_std=0.8)
    shoot = rng.uniform(0.0, 0.07, n) * (rng.random(n) < 0.6)
    base = _on_stem(stems, stem, z) + (0.006 + shoot)[:, None] * fwd - (0.3 * shoot)[:, None] * Z_UP
    youth = np.clip((z - (stems.top[stem] - 0.35)) / 0.35, 0, 1)  # 1 at the growing tip
    length = rng.uniform(0.12, 0.22, n) * (1.0 - 0.45 * youth)
    sh = sheets(
        base,
        fwd,
        up,
        length,
        length * 0.75 * rng.uniform(0.5, 0.7, n),
        elevation=rng.uniform(-0.6, 1.0, n),
        curl=rng.uniform(0.3, 1.6, n),
        fold=rng.uniform(-0.3, 0.4, n),
        wave=rng.uniform(0.0, 0.1, n),
        profile=(rng.uniform(0.35, 0.55, n), 0.65),
        petiole=0.25,
        twist=0.3 * rng.standard_normal(n),
        n_along=10,
        n_across=5,
        rng=rng,
    )
    colour = pick(_LEAF, n, rng, 0.12) * (1.0 + 0.35 * youth)[:, None]
    old = rng.random(n) < 0.04
    colour[old] = pick([[0.2, 0.24, 0.05], [0.15, 0.2, 0.04]], int(old.sum()), rng)
    alb = leaf_texture(colour, sh, rng, midrib=1.2, grain=0.05)
    return sheet_part(sh, 0, alb, stems.plant[stem], 0.25)


def _growing_media(length_m: float, rng: np.random.Generator) -> Part:
    """The hanging gutter and the white-wrapped rock-wool slabs the row grows from (z ~ 0.2-0.32 m)."""
    x_slab = np.arange(-1.0, length_m + 1.0, 1.0) + 0.5
    n = len(x_slab)
    centre = np.concatenate(
        [np.column_stack([x_slab, np.full(n, _ROW_Y), np.full(n, 0.29)]), [[(length_m) / 2, _ROW_Y, 0.235]]]
    )
    half = np.concatenate(
        [np.column_stack([np.full(n, 0.49), np.full(n, 0.075), np.full(n, 0.04)]), [[(length_m + 2) / 2, 0.11, 0.015]]]
    )
    rot = np.repeat(np.eye(3)[None], n + 1, 0)
    v, f = boxes(centre, rot, half)
    colour = np.vstack([pick([[0.6, 0.6, 0.58], [0.55, 0.56, 0.55]], n, rng, 0.05), [[0.25, 0.25, 0.26]]])
    return make_part(v, f, 0, np.repeat(colour, 12, 0), -1, 0.3)


def _pepper_blobs(
    n: int, rng: np.random.Generator, n_theta: int = 14, n_phi: int = 16
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pepper-shaped local grids (top at +z): blocky, 3-4 lobed, tapered, dimpled where the stalk sits.

    Returns local vertices [n, nt, nphi+1, 3], per-vertex theta and phi (for ripeness patterns).
    """
    theta, phi = sphere_grid(n_theta, n_phi)
    rz = rng.uniform(0.03, 0.05, n)
    pointed = rng.random(n) < 0.2
    rz = np.where(pointed, rz * 1.3, rz)
    rxy = rz * np.where(pointed, rng.uniform(0.5, 0.65, n), rng.uniform(0.75, 0.95, n))
    lobes = rng.choice([3, 4], n)[:, None, None]
    lobe_amp = rng.uniform(0.05, 0.13, n)[:, None, None]
    taper = np.where(pointed, 0.6, rng.uniform(0.1, 0.3, n))[:, None, None]
    st, ct = np.sin(theta)[None], np.cos(theta)[None]
    m = 1 + lobe_amp * np.cos(lobes * phi[None] + rng.uniform(0, 2 * np.pi, (n, 1, 1))) * st**0.5
    m = m * (1 - taper * (1 - ct) / 2) * (1 + 0.12 * ct * st)  # broad shoulders, narrower bottom
    z = np.broadcast_to(ct - 0.35 * np.exp(-((theta[None] / 0.45) ** 2)), m.shape)  # dimple at the top
    local = np.stack([m * st * np.cos(phi[None]), m * st * np.sin(phi[None]), z], -1)
    local = local * np.stack([rxy, rxy, rz], -1)[:, None, None, :]
    return local, np.broadcast_to(theta, local.shape[:3]), np.broadcast_to(phi, local.shape[:3])


def _fruit_albedo(
    n: int, faces: np.ndarray, theta: np.ndarray, phi: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Ripeness: green (most, leaf-coloured), yellow, orange, red, or patchily turning (mixed)."""
    kind = rng.choice(5, n, p=[0.42, 0.15, 0.06, 0.22, 0.15])
    green = pick(_FRUIT["green"], n, rng, 0.1)
    ripe = np.select(
        [(kind == 1)[:, None], (kind == 2)[:, None]],
        [pick(_FRUIT["yellow"], n, rng, 0.1), pick(_FRUIT["orange"], n, rng, 0.1)],
        pick(_FRUIT["red"], n, rng, 0.1),
    )
    th = theta.reshape(n, -1)
    ph = phi.reshape(n, -1)
    f_local = faces[: len(faces) // n]
    tri_th = th[:, f_local].mean(-1)
    tri_ph = ph[:, f_local].mean(-1)
    patch = 0.5 + 0.9 * np.cos(tri_ph - rng.uniform(0, 2 * np.pi, (n, 1))) * np.sin(tri_th) + 0.4 * np.cos(tri_th)
    mix = np.where((kind == 0)[:, None], 0.0, np.where((kind == 4)[:, None], np.clip(patch, 0, 1), 1.0))
    alb = green[:, None] * (1 - mix[..., None]) + ripe[:, None] * mix[..., None]
    shine = np.exp(0.04 * rng.standard_normal(tri_th.shape))[..., None]
    albedo: np.ndarray = (alb * shine).reshape(-1, 3)
    return albedo


def _peppers(params: SceneParams, stems: _Stems, rng: np.random.Generator, first_id: int) -> tuple[list[Part], int]:
    """Fruit hanging on short peduncles from stem nodes, tilted, at 0.38-1.5 m (where the harvest is)."""
    plants = np.unique(stems.plant)
    per_plant = rng.poisson(params.fruit_per_plant, len(plants))
    n = int(per_plant.sum())
    if n == 0:
        return [], first_id
    first = np.searchsorted(stems.plant, plants)  # stems are grouped by plant
    count = np.bincount(stems.plant)[plants]
    pick = np.repeat(np.arange(len(plants)), per_plant)
    stem = first[pick] + (rng.random(n) * count[pick]).astype(int)
    top = stems.top[stem]
    z_node = rng.uniform(0.38, np.maximum(np.minimum(top - 0.15, 1.5), 0.5))
    node = _on_stem(stems, stem, z_node)
    # Fruit set where there is light: most hang on the aisle side (-y) of the stem.
    az = np.where(rng.random(n) < 0.65, -np.pi / 2 + rng.uniform(-1.0, 1.0, n), rng.uniform(0, 2 * np.pi, n))
    out = np.stack([np.cos(az), np.sin(az), np.zeros(n)], -1)
    local, theta, phi = _pepper_blobs(n, rng)
    rz = local[:, 0, 0, 2] / (1 - 0.35)  # top pole height / dimple factor -> half length
    tilt = rng.uniform(0, 0.45, n)
    spin = rotations(np.column_stack([np.zeros((n, 2)), rng.uniform(0, 2 * np.pi, n)]))
    rot = rotations(np.column_stack([tilt * -np.sin(az), tilt * np.cos(az), np.zeros(n)])) @ spin
    reach = rng.uniform(0.04, 0.09, n)
    attach = node + reach[:, None] * out - np.array([0, 0, 0.025])
    centre = attach - (rot @ np.array([0.0, 0.0, 1.0])) * (0.7 * rz)[:, None]
    verts = place(local, centre, rot)
    faces = grid_faces(local.shape[1], local.shape[2], n)
    ids = first_id + np.arange(n)
    alb = _fruit_albedo(n, faces, theta, phi, rng)
    t1 = len(faces) // n
    fruit = make_part(verts, faces, 1, alb, np.repeat(ids, t1), 0.7)
    s = np.linspace(0, 1, 5)[None, :, None]
    ped_path = node[:, None] * (1 - s) + attach[:, None] * s + (0.012 * np.sin(np.pi * s)) * Z_UP
    pv, pf = tubes(ped_path, 0.004, 6)
    ped = make_part(pv, pf, 0, np.array([0.09, 0.2, 0.05]), np.repeat(stems.plant[stem], len(pf) // n), 0.2)
    return [fruit, ped], first_id + n


def _clutter(params: SceneParams, length_m: float, stems: _Stems, rng: np.random.Generator) -> list[Part]:
    """Background objects that look like fruit or leaves: strings, clips, tape, labels, sticky traps."""
    c = params.clutter
    if c <= 0:
        return []
    parts = [_strings(stems, rng, min(c, 1.0)), _clips(stems, rng, c)]
    per_m = length_m + 2.0
    parts.append(_tapes(rng.poisson(0.6 * c * per_m), length_m, rng))
    parts.append(_labels(rng.poisson(0.4 * c * per_m), length_m, rng))
    parts.append(_traps(rng.poisson(0.15 * c * per_m), length_m, rng))
    return [p for p in parts if p is not None]


def _strings(stems: _Stems, rng: np.random.Generator, fraction: float) -> Part | None:
    """Support twine spiralling up each stem to the wire at 2.6 m."""
    sel = np.flatnonzero(rng.random(len(stems.top)) < fraction)
    if len(sel) == 0:
        return None
    m = 40
    z = np.linspace(0.35, 2.6, m)[None].repeat(len(sel), 0)
    on = _on_stem(stems, np.repeat(sel, m), z.ravel()).reshape(len(sel), m, 3)
    above = z > stems.top[sel][:, None]
    on[..., :2] = np.where(above[..., None], stems.path[sel, -1, None, :2], on[..., :2])
    w = rng.uniform(5, 9, len(sel))[:, None] * z
    off = 0.011 * np.stack([np.cos(w), np.sin(w)], -1) * (~above)[..., None]
    on[..., :2] += off
    v, f = tubes(on, 0.0012, 4)
    colour = pick([[0.6, 0.58, 0.5], [0.5, 0.45, 0.3], [0.55, 0.55, 0.55]], len(sel), rng, 0.08)
    return make_part(v, f, 0, np.repeat(colour, len(f) // len(sel), 0), -1, 0.1)


def _clips(stems: _Stems, rng: np.random.Generator, c: float) -> Part | None:
    """Plastic truss clips: small coloured rings around the stem (red and yellow ones mimic fruit)."""
    counts = rng.poisson(2.0 * c, len(stems.top))
    stem, _ = per_plant(counts)
    n = len(stem)
    if n == 0:
        return None
    z = rng.uniform(0.5, stems.top[stem])
    centre = _on_stem(stems, stem, z)
    ang = np.linspace(0, 2 * np.pi, 13)[None, :, None]
    r = rng.uniform(0.012, 0.02, n)[:, None, None]
    path = centre[:, None] + r * (np.cos(ang) * [1, 0, 0] + np.sin(ang) * [0, 1, 0]) + 0.004 * np.sin(3 * ang) * Z_UP
    v, f = tubes(path, rng.uniform(0.0025, 0.004, n), 6)
    colour = pick([[0.55, 0.04, 0.03], [0.7, 0.5, 0.03], [0.1, 0.3, 0.08], [0.7, 0.7, 0.68]], n, rng, 0.08)
    return make_part(v, f, 0, np.repeat(colour, len(f) // n, 0), -1, 0.5)


def _tapes(n: int, length_m: float, rng: np.random.Generator) -> Part | None:
    """Hanging, twisting tape strips (red/yellow/white/blue) between the camera and the plants."""
    if n == 0:
        return None
    top = np.stack([rng.uniform(-1, length_m + 1, n), rng.uniform(0.42, 0.75, n), rng.uniform(0.9, 2.1, n)], -1)
    down = unit(np.column_stack([0.2 * rng.standard_normal((n, 2)), -np.ones(n)]))
    up_hint = unit(np.cross(down, np.column_stack([np.cos(a := rng.uniform(0, 2 * np.pi, n)), np.sin(a), np.zeros(n)])))
    sh = sheets(
        top,
        down,
        up_hint,
        rng.uniform(0.1, 0.4, n),
        rng.uniform(0.015, 0.03, n),
        curl=0.3 * rng.standard_normal(n),
        twist=rng.uniform(-4, 4, n),
        profile=(0.0, 0.0),
        n_along=10,
        n_across=2,
    )
    colour = pick([[0.55, 0.04, 0.03], [0.7, 0.5, 0.03], [0.7, 0.7, 0.68], [0.03, 0.1, 0.5]], n, rng, 0.08)
    return sheet_part(sh, 0, leaf_texture(colour, sh, rng, midrib=1.0, grain=0.03), np.full(n, -1), 0.5)


def _labels(n: int, length_m: float, rng: np.random.Generator) -> Part | None:
    """Plant labels and row tags: small flat coloured cards roughly facing the aisle."""
    if n == 0:
        return None
    centre = np.stack([rng.uniform(-1, length_m + 1, n), rng.uniform(0.45, 0.6, n), rng.uniform(0.5, 1.7, n)], -1)
    rot = rotations(
        np.column_stack([0.3 * rng.standard_normal(n), 0.2 * rng.standard_normal(n), 0.4 * rng.standard_normal(n)])
    )
    half = np.column_stack([rng.uniform(0.02, 0.05, n), np.full(n, 0.0008), rng.uniform(0.01, 0.03, n)])
    v, f = boxes(centre, rot, half)
    colour = pick([[0.75, 0.75, 0.72], [0.7, 0.5, 0.03], [0.6, 0.06, 0.04], [0.65, 0.25, 0.02]], n, rng, 0.05)
    return make_part(v, f, 0, np.repeat(colour, 12, 0), -1, 0.3)


def _traps(n: int, length_m: float, rng: np.random.Generator) -> Part | None:
    """Yellow (and some blue) sticky insect traps, speckled with caught insects."""
    if n == 0:
        return None
    top = np.stack([rng.uniform(-1, length_m + 1, n), rng.uniform(0.4, 0.55, n), rng.uniform(1.1, 2.0, n)], -1)
    fwd = np.tile([0.0, 0.0, -1.0], (n, 1))
    face = np.column_stack([0.3 * rng.standard_normal(n), -np.ones(n), np.zeros(n)])
    up = unit(face)
    sh = sheets(top, fwd, up, rng.uniform(0.2, 0.25, n), 0.1, profile=(0.0, 0.0), n_along=13, n_across=6)
    colour = pick([[0.72, 0.6, 0.02], [0.72, 0.6, 0.02], [0.05, 0.15, 0.55]], n, rng, 0.05)
    alb = leaf_texture(colour, sh, rng, midrib=1.0, grain=0.03)
    dots = rng.random(len(alb)) < 0.06
    alb[dots] *= 0.15
    return sheet_part(sh, 0, alb, np.full(n, -1), 0.35)


def _next_row(params: SceneParams, length_m: float, rng: np.random.Generator) -> list[Part]:
    """The next row at y ~ 1.6 m: a mottled foliage wall with loose leaves and a few fruit before it."""
    cell = 0.03
    nx, nz = int(np.ceil((length_m + 2) / cell)) + 1, int(np.ceil(2.6 / cell)) + 1
    X, Z = np.meshgrid(-1 + cell * np.arange(nx), cell * np.arange(nz), indexing="ij")
    Y = _NEXT_ROW_Y + 0.08 * smooth_noise((nx, nz), 3.0, rng) + 0.03 * smooth_noise((nx, nz), 0.8, rng)
    faces = grid_faces(nx, nz, 1)
    lit = smooth_noise((nx, nz), 1.2, rng).ravel()[faces].mean(1)
    colour = (
        np.array([0.03, 0.09, 0.02]) * np.exp(0.35 * np.tanh(lit) + 0.1 * rng.standard_normal((len(faces),)))[:, None]
    )
    wall = make_part(np.stack([X, Y, Z], -1), faces, 0, colour, -1, 0.05)

    n = rng.poisson(70.0 * (length_m + 2) * 2.2)
    base = np.stack([rng.uniform(-1, length_m + 1, n), rng.uniform(1.3, 1.6, n), rng.uniform(0.3, 2.3, n)], -1)
    fwd, up = horizontal_frames(n, rng, roll_std=0.9)
    length = rng.uniform(0.1, 0.2, n)
    sh = sheets(
        base,
        fwd,
        up,
        length,
        0.4 * length,
        elevation=rng.uniform(-0.3, 0.6, n),
        curl=rng.uniform(0.3, 1.4, n),
        profile=(0.5, 0.6),
        n_along=5,
        n_across=3,
    )
    leaves = sheet_part(sh, 0, leaf_texture(pick(_LEAF, n, rng, 0.15), sh, rng, midrib=1.15), np.full(n, -1), 0.2)

    parts = [wall, leaves]
    nf = rng.poisson(0.25 * params.fruit_per_plant * (length_m + 2))
    if nf:
        local, theta, phi = _pepper_blobs(nf, rng, 10, 12)
        centre = np.stack(
            [rng.uniform(-1, length_m + 1, nf), rng.uniform(1.4, 1.52, nf), rng.uniform(0.5, 1.7, nf)], -1
        )
        rot = rotations(np.column_stack([0.3 * rng.standard_normal((nf, 2)), rng.uniform(0, 2 * np.pi, nf)]))
        faces_f = grid_faces(local.shape[1], local.shape[2], nf)
        alb = _fruit_albedo(nf, faces_f, theta, phi, rng)
        ids = 1_000_000 + np.arange(nf)  # far-row fruit: ids that never collide with the near row's
        parts.append(make_part(place(local, centre, rot), faces_f, 1, alb, np.repeat(ids, len(faces_f) // nf), 0.7))
    return parts
