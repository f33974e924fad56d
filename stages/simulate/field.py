"""The SB20-like sugar-beet field: soil height field, beet rosettes in rows, weeds, stones, residue.

:func:`field_parts` draws everything from one rng in a fixed order (soil, stones, residue, beets,
weeds): the order is part of the seed's meaning, so reordering the calls changes every recording.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from stages.simulate.config import FieldParams
from stages.simulate.primitives import (
    Z_UP,
    Part,
    Sheets,
    grid_faces,
    horizontal_frames,
    jitter,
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
)

_SOIL_CELL = 0.012  # m: ~6 px at 640 px over a 1.24 m nadir footprint, fine enough to read as texture
_SOIL_Y = 0.9  # soil spans |y| <= 0.9 m: the 69 deg colour FOV at 0.9-1 m sees about +-0.7 m

_BEET = [[0.06, 0.18, 0.035], [0.075, 0.21, 0.04], [0.055, 0.16, 0.035], [0.09, 0.22, 0.05], [0.07, 0.2, 0.055]]
_GRASS = [[0.12, 0.25, 0.05], [0.16, 0.28, 0.07], [0.085, 0.21, 0.04], [0.14, 0.23, 0.08]]
_BROADLEAF = [[0.08, 0.22, 0.05], [0.11, 0.22, 0.09], [0.07, 0.19, 0.035], [0.13, 0.26, 0.05], [0.09, 0.24, 0.045]]
_CLOVER = [[0.055, 0.17, 0.045], [0.07, 0.2, 0.05], [0.09, 0.22, 0.06]]
_REDDISH = [[0.16, 0.09, 0.07], [0.2, 0.12, 0.08], [0.14, 0.1, 0.06]]  # amaranth-like red leaves
#: Grey SB20 soil (reference-notes: lit soil mean RGB ~(121, 118, 118), R - B ~6): near-neutral, faintly warm.
_SOIL_ALBEDO = np.array([0.188, 0.182, 0.176])

#: Top-view share of a plant's reach disc (pi r^2) that its leaves cover (the rosettes' leaves rise at 30-75 deg and
#: leave gaps; weeds are sparser): what turns FieldParams.cover into a crop spacing and a weed density. Checked on
#: the rendered labels: 2 default recordings (cover 0.04, weed share 0.3) label 2.9 % crop and 1.35 % weed of the
#: pixels outside the robot mask (targets 2.8 and 1.2).
_CROP_FILL = 0.55
_WEED_FILL = 0.35
#: Nominal reach of a weed of size 1, m (grass blades, broadleaf leaves and clover stalks reach ~4-5 cm).
_WEED_REACH = 0.045
_EMERGED = 0.94  # share of sown beet positions with a plant


@dataclass
class _Heightfield:
    x0: float
    y0: float
    cell: float
    z: np.ndarray  # [nx, ny]

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        coords = np.stack([(np.asarray(x) - self.x0) / self.cell, (np.asarray(y) - self.y0) / self.cell])
        z: np.ndarray = ndimage.map_coordinates(self.z, coords.reshape(2, -1), order=1, mode="nearest")
        return z.reshape(np.shape(x))


def crop_spacing_m(params: FieldParams) -> float:
    """The in-row distance between beets that gives the crop its share of the cover (pi r^2 fill per plant)."""
    crop_cover = params.cover * (1.0 - params.weed_share)
    per_plant = _CROP_FILL * np.pi * params.crop_radius_m**2 * _EMERGED
    return float(per_plant / (params.row_spacing * crop_cover))


def weed_density_per_m2(params: FieldParams) -> float:
    """Weeds per square metre that give the weeds their share of the cover."""
    return float(params.cover * params.weed_share / (_WEED_FILL * np.pi * params.weed_radius_m**2))


def field_parts(params: FieldParams, length_m: float, rng: np.random.Generator) -> list[Part]:
    soil, hf = _soil(params, length_m, rng)
    parts = [soil, _stones(length_m, hf, rng), _residue(length_m, hf, rng)]
    crops, next_id = _sugar_beets(params, length_m, hf, rng)
    parts += crops
    parts += _weeds(params, length_m, hf, rng, next_id)
    return parts


def _soil(params: FieldParams, length_m: float, rng: np.random.Generator) -> tuple[Part, _Heightfield]:
    """Soil as a height field: broad undulation, crumbs, clods and faint drill ridges along the rows.

    Albedo carries moisture patches (darker, below the depth sensor's dark threshold in places), a
    crumb-scale texture and rare light pebble specks, so that frames have trackable texture.
    """
    cell = _SOIL_CELL
    x0, y0 = -1.0, -_SOIL_Y
    nx = int(np.ceil((length_m + 2.0) / cell)) + 1
    ny = int(np.ceil(2 * _SOIL_Y / cell)) + 1
    xs, ys = x0 + cell * np.arange(nx), y0 + cell * np.arange(ny)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    shape = (nx, ny)
    clod = smooth_noise(shape, 0.02 / cell, rng)
    lumps = np.maximum(clod - 0.9, 0.0) ** 1.2
    crumbs = smooth_noise(shape, 0.7, rng)
    ridge = np.cos(2 * np.pi * Y / params.row_spacing)
    height = (
        0.012 * smooth_noise(shape, 0.3 / cell, rng)
        + 0.004 * smooth_noise(shape, 0.05 / cell, rng)
        + 0.016 * lumps
        + 0.002 * crumbs
        + 0.006 * ridge
    )
    hf = _Heightfield(x0, y0, cell, height)

    faces = grid_faces(nx, ny, 1)
    bright = (
        0.10 * smooth_noise(shape, 0.025 / cell, rng)
        + 0.2 * lumps
        + 0.08 * crumbs
        + 3.0 * (height - ndimage.uniform_filter(height, 5))
    )
    wet = 1.0 / (1.0 + np.exp(-4.0 * (smooth_noise(shape, 0.25 / cell, rng) - 1.1)))
    tri_b = bright.ravel()[faces].mean(1)
    tri_wet = wet.ravel()[faces].mean(1)
    # one soil colour per recording: brightness varies more than hue (SB20's soil is grey, faintly warm)
    base = _SOIL_ALBEDO * np.exp(0.03 * rng.standard_normal() + 0.015 * rng.standard_normal(3))
    colour = base * np.exp(tri_b + 0.1 * rng.standard_normal(len(faces)))[:, None]
    colour = colour * (1.0 - 0.2 * tri_wet[:, None])  # damp patches, faint: SB20's sunny soil is dry
    speck = rng.random(len(faces)) < 0.006
    colour[speck] = rng.uniform(0.18, 0.32, (speck.sum(), 1)) * np.array([1.0, 0.95, 0.85])
    verts = np.stack([X, Y, height], -1)
    return make_part(verts, faces, 0, colour, -1, 0.0), hf


def _uniform_xy(count: int, length_m: float, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
    x = rng.uniform(-1.0 + margin, length_m + 1.0 - margin, count)
    y = rng.uniform(-_SOIL_Y + margin, _SOIL_Y - margin, count)
    return np.stack([x, y], -1)


def _stones(length_m: float, hf: _Heightfield, rng: np.random.Generator) -> Part:
    """Half-buried stones: small, greyish, lumpy ellipsoids, a few per square metre."""
    n = rng.poisson(5.0 * (length_m + 2.0) * 2 * _SOIL_Y)
    xy = _uniform_xy(n, length_m, rng)
    radii = rng.uniform(0.006, 0.03, (n, 1)) * np.stack(
        [np.ones(n), rng.uniform(0.6, 1.0, n), rng.uniform(0.35, 0.7, n)], -1
    )
    theta, phi = sphere_grid(7, 10)
    bumps = (
        1.0
        + 0.12 * np.cos(2 * phi[None] + rng.uniform(0, 2 * np.pi, (n, 1, 1))) * np.sin(theta[None])
        + 0.08 * np.cos(3 * theta[None] + rng.uniform(0, 2 * np.pi, (n, 1, 1)))
    )
    local = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)[None]
    local = local * bumps[..., None] * radii[:, None, None, :]
    rot = rotations(
        np.stack([0.3 * rng.standard_normal(n), 0.3 * rng.standard_normal(n), rng.uniform(0, 2 * np.pi, n)], -1)
    )
    centre = np.column_stack([xy, hf(xy[:, 0], xy[:, 1]) - 0.25 * radii[:, 2]])
    verts = place(local, centre, rot)
    faces = grid_faces(7, 11, n)
    t1 = len(faces) // max(n, 1)
    colour = pick([[0.30, 0.28, 0.25], [0.22, 0.20, 0.18], [0.38, 0.33, 0.27], [0.12, 0.11, 0.10]], n, rng)
    alb = np.repeat(colour, t1, 0) * np.exp(0.05 * rng.standard_normal((n * t1, 1)))
    return make_part(verts, faces, 0, alb, -1, 0.1)


def _residue(length_m: float, hf: _Heightfield, rng: np.random.Generator) -> Part:
    """Straw and dead leaf residue lying on the soil: grass-like but background, a classic confuser."""
    n = rng.poisson(1.2 * (length_m + 2.0) * 2 * _SOIL_Y)
    xy = _uniform_xy(n, length_m, rng)
    fwd, up = horizontal_frames(n, rng, roll_std=0.3)
    base = np.column_stack([xy, hf(xy[:, 0], xy[:, 1]) + 0.002])
    sh = sheets(
        base,
        fwd,
        up,
        rng.uniform(0.03, 0.12, n),
        rng.uniform(0.003, 0.008, n),
        elevation=rng.uniform(0.0, 0.12, n),
        curl=rng.uniform(0.0, 0.3, n),
        profile=(0.05, 0.3),
        n_along=5,
        n_across=2,
    )
    colour = pick([[0.3, 0.25, 0.15], [0.22, 0.18, 0.11], [0.34, 0.3, 0.2]], n, rng)
    return sheet_part(sh, 0, leaf_texture(colour, sh, rng, midrib=1.0), np.full(n, -1), 0.05)


def _sugar_beets(
    params: FieldParams, length_m: float, hf: _Heightfield, rng: np.random.Generator
) -> tuple[list[Part], int]:
    """Sugar-beet rosettes in rows along x: 6-12 leaves each, older leaves longer, flatter, droopier; spaced in the
    row so that the crop covers its share of ``params.cover``."""
    k_max = int(np.floor((_SOIL_Y - 0.1) / params.row_spacing))
    rows = params.row_spacing * np.arange(-k_max, k_max + 1)
    spacing = crop_spacing_m(params)
    xs = np.arange(-1.0 + 0.1, length_m + 1.0 - 0.1, spacing)
    px = (xs[None] + 0.1 * spacing * rng.standard_normal((len(rows), len(xs)))).ravel()
    py = (rows[:, None] + 0.008 * rng.standard_normal((len(rows), len(xs)))).ravel()
    keep = rng.random(len(px)) < _EMERGED  # a few seeds did not emerge
    px, py = px[keep], py[keep]
    n_plants = len(px)
    if n_plants == 0:
        return [], 0
    size = params.crop_radius_m * np.exp(0.12 * rng.standard_normal(n_plants))
    n_leaves = rng.integers(6, 13, n_plants)
    plant, rank = per_plant(n_leaves)
    young = rank / np.repeat(n_leaves - 1, n_leaves)  # 0 = oldest (outer) .. 1 = youngest (inner)
    n = len(plant)

    azimuth = rng.uniform(0, 2 * np.pi, n_plants)[plant] + np.deg2rad(137.5) * rank + 0.2 * rng.standard_normal(n)
    fwd, up = horizontal_frames(n, rng, azimuth, roll_std=0.15)
    length = size[plant] * (1.0 - 0.45 * young**1.5) * rng.uniform(0.85, 1.15, n)
    centre = np.column_stack([px, py, hf(px, py) + 0.004])
    base = centre[plant] + 0.004 * fwd
    petiole = rng.uniform(0.2, 0.35, n)
    sh = sheets(
        base,
        fwd,
        up,
        length,
        length * rng.uniform(0.45, 0.6, n),
        elevation=np.deg2rad(30 + 45 * young + 8 * rng.standard_normal(n)),
        curl=(1.3 - 0.8 * young) * rng.uniform(0.7, 1.2, n),
        fold=rng.uniform(0.1, 0.5, n),
        wave=rng.uniform(0.05, 0.2, n),
        wave_freq=rng.uniform(2.5, 5.0, n),
        profile=(0.45, 0.55),
        petiole=petiole,
        n_along=11,
        n_across=7,
        rng=rng,
    )
    _keep_above_soil(sh, hf)
    plant_colour = pick(_BEET, n_plants, rng, 0.1)
    colour = jitter(plant_colour[plant], rng, 0.06) * (1.0 + 0.15 * young)[:, None]
    pet_colour = jitter(np.tile([0.2, 0.3, 0.12], (n, 1)), rng, 0.1)
    alb = leaf_texture(colour, sh, rng, tip=-0.1, petiole=petiole, petiole_colour=pet_colour)
    return [sheet_part(sh, 1, alb, plant, 0.15)], n_plants


def _keep_above_soil(sh: Sheets, hf: _Heightfield, clearance: float = 0.002) -> None:
    """Flatten drooping leaf tips onto the soil instead of letting them pierce it."""
    v = sh.vertices
    ground = hf(v[..., 0], v[..., 1]) + clearance
    v[..., 2] = np.maximum(v[..., 2], ground)


def _weeds(
    params: FieldParams, length_m: float, hf: _Heightfield, rng: np.random.Generator, first_id: int
) -> list[Part]:
    """Weeds of three growth forms, as many per m^2 as their share of the cover needs, uniformly placed (also inside
    rows), smaller than the crop.

    Greens overlap the crop's on purpose: in SB20 weeds are told apart by shape and position, not by colour (and a
    few broadleaf weeds are reddish).
    """
    area = (length_m + 2.0) * 2 * _SOIL_Y
    count = rng.poisson(weed_density_per_m2(params) * area)
    if count == 0:
        return []
    xy = _uniform_xy(count, length_m, rng, margin=0.02)
    ground = np.column_stack([xy, hf(xy[:, 0], xy[:, 1]) + 0.003])
    species = rng.choice(3, count, p=[0.35, 0.4, 0.25])
    ids = first_id + np.arange(count)
    size = np.exp(0.35 * rng.standard_normal(count)) * (params.weed_radius_m / _WEED_REACH)
    reddish = rng.random(count) < params.reddish_weeds
    grass, broadleaf, clover = (species == kind for kind in range(3))
    parts: list[Part] = []
    if grass.any():
        parts += _grass(ground[grass], size[grass], ids[grass], hf, rng)
    if broadleaf.any():
        parts += _broadleaf(ground[broadleaf], size[broadleaf], ids[broadleaf], hf, rng, reddish[broadleaf])
    if clover.any():
        parts += _clover(ground[clover], size[clover], ids[clover], hf, rng)
    return parts


def _grass(
    ground: np.ndarray, size: np.ndarray, ids: np.ndarray, hf: _Heightfield, rng: np.random.Generator
) -> list[Part]:
    """Grass-like weeds: tufts of thin, arching, twisting blades."""
    plant, _ = per_plant(rng.integers(3, 10, len(ground)))
    n = len(plant)
    fwd, up = horizontal_frames(n, rng, roll_std=0.3)
    base = ground[plant] + 0.003 * fwd
    sh = sheets(
        base,
        fwd,
        up,
        0.08 * size[plant] * rng.uniform(0.5, 1.4, n),
        rng.uniform(0.003, 0.007, n),
        elevation=rng.uniform(0.9, 1.45, n),
        curl=rng.uniform(0.8, 2.2, n),
        twist=rng.uniform(-1.5, 1.5, n),
        fold=0.3,
        profile=(0.05, 0.8),
        n_along=9,
        n_across=3,
    )
    _keep_above_soil(sh, hf)
    colour = jitter(pick(_GRASS, len(ground), rng, 0.1)[plant], rng, 0.05)
    return [sheet_part(sh, 2, leaf_texture(colour, sh, rng, midrib=1.05, tip=0.2), ids[plant], 0.1)]


def _broadleaf(
    ground: np.ndarray,
    size: np.ndarray,
    ids: np.ndarray,
    hf: _Heightfield,
    rng: np.random.Generator,
    reddish: np.ndarray,
) -> list[Part]:
    """Broadleaf rosette weeds (chenopodium/amaranth-like): few ovate to diamond leaves, low."""
    counts = rng.integers(4, 11, len(ground))
    plant, rank = per_plant(counts)
    n = len(plant)
    young = rank / np.repeat(counts - 1, counts)
    az = rng.uniform(0, 2 * np.pi, len(ground))[plant] + np.deg2rad(137.5) * rank
    fwd, up = horizontal_frames(n, rng, az, roll_std=0.2)
    length = 0.045 * size[plant] * (1.0 - 0.4 * young) * rng.uniform(0.8, 1.2, n)
    sh = sheets(
        ground[plant] + 0.002 * fwd,
        fwd,
        up,
        length,
        length * rng.uniform(0.5, 0.85, n),
        elevation=np.deg2rad(rng.uniform(15, 45, n) + 30 * young),
        curl=rng.uniform(0.3, 1.1, n),
        fold=rng.uniform(0.0, 0.4, n),
        profile=(rng.uniform(0.4, 0.9, n), rng.uniform(0.5, 0.9, n)),
        petiole=rng.uniform(0.1, 0.3, n),
        n_along=8,
        n_across=5,
    )
    _keep_above_soil(sh, hf)
    plant_colour = pick(_BROADLEAF, len(ground), rng, 0.12)
    plant_colour[reddish] = pick(_REDDISH, int(reddish.sum()), rng, 0.12)
    colour = jitter(plant_colour[plant], rng, 0.05)
    alb = leaf_texture(colour, sh, rng, midrib=1.1)
    return [sheet_part(sh, 2, alb, ids[plant], 0.1)]


def _clover(
    ground: np.ndarray, size: np.ndarray, ids: np.ndarray, hf: _Heightfield, rng: np.random.Generator
) -> list[Part]:
    """Clover-like weeds: stalks, each ending in three round leaflets with a pale chevron band."""
    plant, _ = per_plant(rng.integers(2, 7, len(ground)))
    n_stalk = len(plant)
    az = rng.uniform(0, 2 * np.pi, n_stalk)
    reach = 0.035 * size[plant] * rng.uniform(0.6, 1.3, n_stalk)
    lift = reach * rng.uniform(0.4, 1.0, n_stalk)
    s = np.linspace(0, 1, 5)[None, :, None]
    dirn = np.stack([np.cos(az), np.sin(az), np.zeros(n_stalk)], -1)[:, None]
    path = (
        ground[plant][:, None] + s * reach[:, None, None] * dirn + (np.sin(s * np.pi / 2) * lift[:, None, None]) * Z_UP
    )
    sv, sf = tubes(path, 0.0008, 4)
    colour_plant = pick(_CLOVER, len(ground), rng, 0.1)
    stalks = make_part(
        sv,
        sf,
        2,
        np.repeat(colour_plant[plant] * 1.3, len(sf) // n_stalk, 0),
        np.repeat(ids[plant], len(sf) // n_stalk),
        0.05,
    )

    stalk = np.repeat(np.arange(n_stalk), 3)
    n = len(stalk)
    leaf_az = az[stalk] + np.tile([0.0, 2 * np.pi / 3, 4 * np.pi / 3], n_stalk) + 0.15 * rng.standard_normal(n)
    fwd, up = horizontal_frames(n, rng, leaf_az, roll_std=0.2)
    length = 0.013 * size[plant][stalk] * rng.uniform(0.8, 1.2, n)
    sh = sheets(
        path[stalk, -1],
        fwd,
        up,
        length,
        length * rng.uniform(0.85, 1.05, n),
        elevation=rng.uniform(-0.1, 0.4, n),
        curl=rng.uniform(0.0, 0.4, n),
        fold=0.25,
        profile=(0.45, 0.45),
        n_along=6,
        n_across=5,
    )
    _keep_above_soil(sh, hf)
    colour = colour_plant[plant][stalk]
    leaf_alb = leaf_texture(colour, sh, rng, midrib=1.0).reshape(n, -1, 3)
    band = (np.abs(sh.s - 0.55 + 0.2 * np.abs(sh.t)) < 0.08) & (rng.random(n) < 0.6)[:, None]
    alb = np.where(band[..., None], leaf_alb * 1.6 + 0.03, leaf_alb).reshape(-1, 3)
    return [stalks, sheet_part(sh, 2, alb, ids[plant][stalk], 0.1)]
