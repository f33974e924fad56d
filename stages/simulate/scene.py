"""Procedural scenes for the simulator: an SB20-like sugar-beet field and a BUP20-like pepper row.

A scene is one static triangle soup in world metres (x = driving direction, y = left, z = up; the
robot drives from x = 0 to x = ``length_m`` at y = 0) with per-triangle class, albedo, instance and
gloss. Keeping it as plain numpy arrays makes it cheap to rebuild from a seed, to pickle into worker
processes and to hash; the Embree acceleration structure is derived data, built lazily on first use
and never pickled.

Every mesh is built vectorised: each primitive family (leaf sheets, tubes, blobs, boxes) turns
per-object parameter arrays into one ``[N, rows, cols, 3]`` vertex grid, so a 10 m recording of a
few hundred thousand triangles builds in about a second instead of minutes of per-triangle Python.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from scipy import ndimage

from stages.simulate.config import SceneParams

if TYPE_CHECKING:  # open3d is imported lazily: building or pickling a scene must not need it
    import open3d as o3d

FIELD_CLASSES = ["background", "crop", "weed"]
GLASSHOUSE_CLASSES = ["background", "fruit"]
CLASS_NAMES: dict[str, list[str]] = {"field": FIELD_CLASSES, "glasshouse": GLASSHOUSE_CLASSES}

_Z = np.array([0.0, 0.0, 1.0])
T = TypeVar("T")


# ----------------------------------------------------------------------------------------------
# The scene container
# ----------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Scene:
    """A static scene: triangles with what the renderer needs to label, shade and identify them.

    ``triangle_gloss`` (0 = matte .. 1 = plastic/waxy) only feeds the optional specular term of
    :func:`stages.simulate.render.shade`; it defaults to all-matte so hand-made test scenes can omit it.
    """

    vertices: np.ndarray  # [V, 3] float32, world metres
    triangles: np.ndarray  # [T, 3] int32
    triangle_class: np.ndarray  # [T] uint8, index into class_names
    triangle_albedo: np.ndarray  # [T, 3] float32, linear RGB in [0, 1]
    triangle_instance: np.ndarray  # [T] int32, plant/object id, -1 for soil/background
    class_names: list[str]
    triangle_gloss: np.ndarray | None = None  # [T] float32 in [0, 1]
    preset: str = ""
    _derived: dict[str, Any] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int32)
        self.triangle_class = np.ascontiguousarray(self.triangle_class, dtype=np.uint8)
        self.triangle_albedo = np.ascontiguousarray(self.triangle_albedo, dtype=np.float32)
        self.triangle_instance = np.ascontiguousarray(self.triangle_instance, dtype=np.int32)
        n = len(self.triangles)
        if self.triangle_gloss is None:
            self.triangle_gloss = np.zeros(n, np.float32)
        self.triangle_gloss = np.ascontiguousarray(self.triangle_gloss, dtype=np.float32)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"Scene.vertices must be [V, 3], got {self.vertices.shape}")
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise ValueError(f"Scene.triangles must be [T, 3], got {self.triangles.shape}")
        for name in ("triangle_class", "triangle_albedo", "triangle_instance", "triangle_gloss"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"Scene.{name} has {len(getattr(self, name))} rows for {n} triangles")
        if n and int(self.triangle_class.max()) >= len(self.class_names):
            raise ValueError(
                f"triangle_class goes up to {self.triangle_class.max()} but only "
                f"{len(self.class_names)} class names are given"
            )

    @property
    def num_triangles(self) -> int:
        return len(self.triangles)

    @property
    def raycaster(self) -> o3d.t.geometry.RaycastingScene:
        """The Embree scene, built on first use (about 0.1-0.3 s) and cached for every later frame."""
        return self.derived("raycaster", self._build_raycaster)

    def derived(self, key: str, build: Callable[[], T]) -> T:
        """A value computed from the arrays once and cached on the scene, never pickled.

        The arrays must not be modified after the first call (the cache would go stale).
        """
        if key not in self._derived:
            self._derived[key] = build()
        return self._derived[key]

    def _build_raycaster(self) -> o3d.t.geometry.RaycastingScene:
        import open3d as o3d

        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(
            o3d.core.Tensor.from_numpy(self.vertices),
            o3d.core.Tensor.from_numpy(self.triangles.astype(np.uint32)),
        )
        return rc

    def __getstate__(self) -> dict[str, Any]:
        # The Embree handle is neither picklable nor worth shipping: workers rebuild it on demand.
        state = self.__dict__.copy()
        state["_derived"] = {}
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)


def build_scene(preset: str, params: SceneParams, length_m: float, rng: np.random.Generator) -> Scene:
    """Build the scene of one recording; the same rng state always gives the same arrays.

    The scene covers one metre beyond either end of the drive so that the camera's footprint never
    runs off the modelled world at the start or end of a recording.
    """
    if preset not in CLASS_NAMES:
        raise ValueError(f"unknown scene preset {preset!r}; choose one of {sorted(CLASS_NAMES)}")
    if not length_m > 0:
        raise ValueError(f"length_m must be positive, got {length_m}")
    parts = _field_parts(params, length_m, rng) if preset == "field" else _glasshouse_parts(params, length_m, rng)
    return _assemble(parts, CLASS_NAMES[preset], preset)


# ----------------------------------------------------------------------------------------------
# Mesh parts and their assembly
# ----------------------------------------------------------------------------------------------


@dataclass
class _Part:
    """Triangles of one primitive family, with local vertex indices."""

    vertices: np.ndarray
    triangles: np.ndarray
    cls: np.ndarray
    albedo: np.ndarray
    instance: np.ndarray
    gloss: np.ndarray


def _part(
    vertices: np.ndarray, triangles: np.ndarray, cls: Any, albedo: np.ndarray, instance: Any, gloss: Any
) -> _Part:
    """Broadcast per-object or scalar attributes to one value per triangle."""
    t = len(triangles)
    albedo = np.clip(np.broadcast_to(albedo, (t, 3)), 0.0, 1.0)
    return _Part(
        vertices.reshape(-1, 3),
        triangles,
        np.broadcast_to(np.asarray(cls, np.uint8), (t,)),
        albedo,
        np.broadcast_to(np.asarray(instance, np.int32), (t,)),
        np.broadcast_to(np.asarray(gloss, np.float32), (t,)),
    )


def _assemble(parts: list[_Part], class_names: list[str], preset: str) -> Scene:
    parts = [p for p in parts if len(p.triangles)]
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    return Scene(
        vertices=np.concatenate([p.vertices for p in parts]).astype(np.float32),
        triangles=np.concatenate([p.triangles + o for p, o in zip(parts, offsets)]).astype(np.int32),
        triangle_class=np.concatenate([p.cls for p in parts]),
        triangle_albedo=np.concatenate([p.albedo for p in parts]).astype(np.float32),
        triangle_instance=np.concatenate([p.instance for p in parts]),
        class_names=list(class_names),
        triangle_gloss=np.concatenate([p.gloss for p in parts]),
        preset=preset,
    )


def _grid_faces(rows: int, cols: int, count: int) -> np.ndarray:
    """Triangles of ``count`` consecutive rows x cols vertex grids; triangle 2q and 2q+1 tile quad q."""
    r, c = np.divmod(np.arange((rows - 1) * (cols - 1)), cols - 1)
    a = r * cols + c
    quads = np.stack([np.stack([a, a + cols, a + 1], -1), np.stack([a + 1, a + cols, a + cols + 1], -1)], 1)
    one = quads.reshape(-1, 3)
    return (one[None] + (np.arange(count) * rows * cols)[:, None, None]).reshape(-1, 3)


def _grid_params(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column position (0..1) of each triangle of one grid, to texture it procedurally."""
    r, c = np.divmod(np.arange((rows - 1) * (cols - 1)), cols - 1)
    r = np.repeat(r, 2) + 0.5
    c = np.repeat(c, 2) + 0.5
    return r / max(rows - 1, 1), c / max(cols - 1, 1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _col(a: Any, n: int) -> np.ndarray:
    """A per-object parameter as an [n] float array (scalars broadcast)."""
    return np.broadcast_to(np.asarray(a, np.float64), (n,)).astype(np.float64)


def _smooth_noise(shape: tuple[int, ...], sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian-filtered white noise scaled to unit std: the one texture/relief primitive used here."""
    f = ndimage.gaussian_filter(rng.standard_normal(shape), sigma, mode="wrap")
    return f / max(float(f.std()), 1e-12)


def _jitter(colours: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    """Multiplicative log-normal colour jitter, per row: brightness plus a little hue."""
    n = len(colours)
    return colours * np.exp(sigma * rng.standard_normal((n, 1)) + 0.35 * sigma * rng.standard_normal((n, 3)))


def _pick(palette: list[list[float]], n: int, rng: np.random.Generator, sigma: float = 0.12) -> np.ndarray:
    return _jitter(np.asarray(palette, np.float64)[rng.integers(0, len(palette), n)], rng, sigma)


# ----------------------------------------------------------------------------------------------
# Primitive families
# ----------------------------------------------------------------------------------------------


@dataclass
class _Sheets:
    """Bent, tapered sheets (leaves, grass blades, tape): vertices plus each triangle's (s, t)."""

    vertices: np.ndarray  # [N, na, nc, 3]
    triangles: np.ndarray
    s: np.ndarray  # [N, T1] position along the sheet, 0 at the base
    t: np.ndarray  # [N, T1] position across, -1..1


def _sheets(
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
) -> _Sheets:
    """Sheets whose midrib is an arc in the (fwd, up) plane and whose half-width follows a beta-like
    profile ``u^a (1-u)^b`` (a = b = 0.5: ellipse; small a: grass blade; a = b = 0: tape).

    Why arcs: a leaf that starts at ``elevation`` and bends down by ``curl`` radians over its length
    gives the self-shadowing, foreshortened look of real rosettes from a nadir camera, which flat
    ellipses do not. ``fold`` lifts the edges (V-shaped midrib), ``wave`` crinkles them, ``twist``
    rotates the cross-section along the midrib (grass blades, hanging tape).
    """
    n = len(base)
    fwd, up = _unit(fwd), _unit(up)
    side0 = _unit(np.cross(up, fwd))
    length, width = _col(length, n), _col(width, n)
    elevation, curl, fold = _col(elevation, n), _col(curl, n), _col(fold, n)
    twist, wave, wave_freq, petiole = _col(twist, n), _col(wave, n), _col(wave_freq, n), _col(petiole, n)
    pa, pb = _col(profile[0], n), _col(profile[1], n)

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

    rs, cs = _grid_params(n_along, n_across)
    return _Sheets(
        verts,
        _grid_faces(n_along, n_across, n),
        np.broadcast_to(rs, (n, len(rs))),
        np.broadcast_to(cs * 2 - 1, (n, len(cs))),
    )


def _tubes(path: np.ndarray, radius: Any, n_seg: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Open tubes around polylines [N, M, 3] (stems, strings, rails, stalks, rings)."""
    n, m, _ = path.shape
    radius = (
        np.broadcast_to(np.asarray(radius, np.float64), (n, m))
        if np.ndim(radius) != 1
        else np.broadcast_to(np.asarray(radius, np.float64)[:, None], (n, m))
    )
    tangent = _unit(np.gradient(path, axis=1))
    mean_t = _unit(tangent.mean(1))
    ref = np.where(np.abs(mean_t @ _Z)[:, None] < 0.9, _Z, np.array([1.0, 0.0, 0.0]))
    n1 = _unit(np.cross(tangent, ref[:, None]))
    n2 = np.cross(tangent, n1)
    phi = np.linspace(0.0, 2 * np.pi, n_seg + 1)
    ring = np.cos(phi)[:, None] * n1[:, :, None] + np.sin(phi)[:, None] * n2[:, :, None]  # [N, M, S+1, 3]
    verts = path[:, :, None] + radius[:, :, None, None] * ring
    return verts, _grid_faces(m, n_seg + 1, n)


def _sphere_grid(n_theta: int, n_phi: int) -> tuple[np.ndarray, np.ndarray]:
    theta = np.linspace(0.0, np.pi, n_theta)[:, None]
    phi = np.linspace(0.0, 2 * np.pi, n_phi + 1)[None]
    return np.broadcast_to(theta, (n_theta, n_phi + 1)), np.broadcast_to(phi, (n_theta, n_phi + 1))


def _place(local: np.ndarray, centre: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Object-local vertex grids [N, ..., 3] to world with per-object rotation [N, 3, 3] and centre."""
    n = len(local)
    flat = local.reshape(n, -1, 3)
    world = np.einsum("nij,nkj->nki", rotation, flat) + centre[:, None]
    return world.reshape(local.shape)


def _rotations(rotvec: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rotvec).as_matrix()


def _boxes(centre: np.ndarray, rotation: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    return _place(local, centre, rotation), (faces[None] + 8 * np.arange(n)[:, None, None]).reshape(-1, 3)


def _horizontal_frames(
    n: int, rng: np.random.Generator, azimuth: np.ndarray | None = None, roll_std: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(fwd, up) pairs: fwd horizontal at ``azimuth``, up = world z rolled about fwd by N(0, roll_std)."""
    az = rng.uniform(0, 2 * np.pi, n) if azimuth is None else azimuth
    fwd = np.stack([np.cos(az), np.sin(az), np.zeros(n)], -1)
    side = np.stack([-np.sin(az), np.cos(az), np.zeros(n)], -1)
    roll = roll_std * rng.standard_normal(n) if roll_std else np.zeros(n)
    up = np.cos(roll)[:, None] * _Z + np.sin(roll)[:, None] * side
    return fwd, up


def _leaf_texture(
    colour: np.ndarray,
    sh: _Sheets,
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
        is_pet = sh.s < _col(petiole, n)[:, None]
        alb = np.where(is_pet[..., None], petiole_colour[:, None, :], alb)
    return alb.reshape(-1, 3)


def _sheet_part(sh: _Sheets, cls: int, albedo: np.ndarray, instance: np.ndarray, gloss: Any) -> _Part:
    n, t1 = sh.s.shape
    inst = np.repeat(np.asarray(instance, np.int32), t1) if np.ndim(instance) else instance
    g = np.repeat(np.asarray(gloss, np.float32), t1) if np.ndim(gloss) else gloss
    return _part(sh.vertices, sh.triangles, cls, albedo, inst, g)


# ----------------------------------------------------------------------------------------------
# Field (SB20-like): soil, sugar-beet rows, weeds, stones, residue
# ----------------------------------------------------------------------------------------------

_SOIL_CELL = 0.012  # m: ~6 px at 640 px over a 1.24 m nadir footprint, fine enough to read as texture
_SOIL_Y = 0.9  # soil spans |y| <= 0.9 m: the 69 deg colour FOV at 0.9-1 m sees about +-0.7 m

_BEET = [[0.06, 0.18, 0.035], [0.075, 0.21, 0.04], [0.055, 0.16, 0.035], [0.09, 0.22, 0.05], [0.07, 0.2, 0.055]]
_GRASS = [[0.12, 0.25, 0.05], [0.16, 0.28, 0.07], [0.085, 0.21, 0.04], [0.14, 0.23, 0.08]]
_BROADLEAF = [[0.08, 0.22, 0.05], [0.11, 0.22, 0.09], [0.07, 0.19, 0.035], [0.13, 0.26, 0.05], [0.09, 0.24, 0.045]]
_CLOVER = [[0.055, 0.17, 0.045], [0.07, 0.2, 0.05], [0.09, 0.22, 0.06]]


@dataclass
class _Heightfield:
    x0: float
    y0: float
    cell: float
    z: np.ndarray  # [nx, ny]

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        coords = np.stack([(np.asarray(x) - self.x0) / self.cell, (np.asarray(y) - self.y0) / self.cell])
        return ndimage.map_coordinates(self.z, coords.reshape(2, -1), order=1, mode="nearest").reshape(np.shape(x))


def _field_parts(params: SceneParams, length_m: float, rng: np.random.Generator) -> list[_Part]:
    soil, hf = _soil(params, length_m, rng)
    parts = [soil, _stones(length_m, hf, rng), _residue(length_m, hf, rng)]
    crops, next_id = _sugar_beets(params, length_m, hf, rng)
    parts += crops
    parts += _weeds(params, length_m, hf, rng, next_id)
    return parts


def _soil(params: SceneParams, length_m: float, rng: np.random.Generator) -> tuple[_Part, _Heightfield]:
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
    clod = _smooth_noise(shape, 0.02 / cell, rng)
    lumps = np.maximum(clod - 0.9, 0.0) ** 1.2
    crumbs = _smooth_noise(shape, 0.7, rng)
    ridge = np.cos(2 * np.pi * Y / params.row_spacing)
    height = (
        0.012 * _smooth_noise(shape, 0.3 / cell, rng)
        + 0.004 * _smooth_noise(shape, 0.05 / cell, rng)
        + 0.016 * lumps
        + 0.002 * crumbs
        + 0.006 * ridge
    )
    hf = _Heightfield(x0, y0, cell, height)

    faces = _grid_faces(nx, ny, 1)
    bright = (
        0.10 * _smooth_noise(shape, 0.025 / cell, rng)
        + 0.2 * lumps
        + 0.08 * crumbs
        + 3.0 * (height - ndimage.uniform_filter(height, 5))
    )
    wet = 1.0 / (1.0 + np.exp(-4.0 * (_smooth_noise(shape, 0.25 / cell, rng) - 1.1)))
    tri_b = bright.ravel()[faces].mean(1)
    tri_wet = wet.ravel()[faces].mean(1)
    # one soil colour per recording: brightness varies more than hue (soils are brown, not pink)
    base = np.array([0.21, 0.165, 0.11]) * np.exp(0.1 * rng.standard_normal() + 0.02 * rng.standard_normal(3))
    colour = base * np.exp(tri_b + 0.1 * rng.standard_normal(len(faces)))[:, None]
    colour = colour * (1.0 - 0.55 * tri_wet[:, None] * np.array([1.0, 1.05, 1.1]))
    speck = rng.random(len(faces)) < 0.006
    colour[speck] = rng.uniform(0.18, 0.32, (speck.sum(), 1)) * np.array([1.0, 0.95, 0.85])
    verts = np.stack([X, Y, height], -1)
    return _part(verts, faces, 0, colour, -1, 0.0), hf


def _uniform_xy(count: int, length_m: float, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
    x = rng.uniform(-1.0 + margin, length_m + 1.0 - margin, count)
    y = rng.uniform(-_SOIL_Y + margin, _SOIL_Y - margin, count)
    return np.stack([x, y], -1)


def _stones(length_m: float, hf: _Heightfield, rng: np.random.Generator) -> _Part:
    """Half-buried stones: small, greyish, lumpy ellipsoids, a few per square metre."""
    n = rng.poisson(5.0 * (length_m + 2.0) * 2 * _SOIL_Y)
    xy = _uniform_xy(n, length_m, rng)
    radii = rng.uniform(0.006, 0.03, (n, 1)) * np.stack(
        [np.ones(n), rng.uniform(0.6, 1.0, n), rng.uniform(0.35, 0.7, n)], -1
    )
    theta, phi = _sphere_grid(7, 10)
    bumps = (
        1.0
        + 0.12 * np.cos(2 * phi[None] + rng.uniform(0, 2 * np.pi, (n, 1, 1))) * np.sin(theta[None])
        + 0.08 * np.cos(3 * theta[None] + rng.uniform(0, 2 * np.pi, (n, 1, 1)))
    )
    local = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)[None]
    local = local * bumps[..., None] * radii[:, None, None, :]
    rot = _rotations(
        np.stack([0.3 * rng.standard_normal(n), 0.3 * rng.standard_normal(n), rng.uniform(0, 2 * np.pi, n)], -1)
    )
    centre = np.column_stack([xy, hf(xy[:, 0], xy[:, 1]) - 0.25 * radii[:, 2]])
    verts = _place(local, centre, rot)
    faces = _grid_faces(7, 11, n)
    t1 = len(faces) // max(n, 1)
    colour = _pick([[0.30, 0.28, 0.25], [0.22, 0.20, 0.18], [0.38, 0.33, 0.27], [0.12, 0.11, 0.10]], n, rng)
    alb = np.repeat(colour, t1, 0) * np.exp(0.05 * rng.standard_normal((n * t1, 1)))
    return _part(verts, faces, 0, alb, -1, 0.1)


def _residue(length_m: float, hf: _Heightfield, rng: np.random.Generator) -> _Part:
    """Straw and dead leaf residue lying on the soil: grass-like but background, a classic confuser."""
    n = rng.poisson(1.2 * (length_m + 2.0) * 2 * _SOIL_Y)
    xy = _uniform_xy(n, length_m, rng)
    fwd, up = _horizontal_frames(n, rng, roll_std=0.3)
    base = np.column_stack([xy, hf(xy[:, 0], xy[:, 1]) + 0.002])
    sh = _sheets(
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
    colour = _pick([[0.3, 0.25, 0.15], [0.22, 0.18, 0.11], [0.34, 0.3, 0.2]], n, rng)
    return _sheet_part(sh, 0, _leaf_texture(colour, sh, rng, midrib=1.0), np.full(n, -1), 0.05)


def _sugar_beets(
    params: SceneParams, length_m: float, hf: _Heightfield, rng: np.random.Generator
) -> tuple[list[_Part], int]:
    """Sugar-beet rosettes in rows along x: 6-12 leaves each, older leaves longer, flatter, droopier."""
    k_max = int(np.floor((_SOIL_Y - 0.1) / params.row_spacing))
    rows = params.row_spacing * np.arange(-k_max, k_max + 1)
    xs = np.arange(-1.0 + 0.1, length_m + 1.0 - 0.1, params.plant_spacing)
    px = (xs[None] + 0.1 * params.plant_spacing * rng.standard_normal((len(rows), len(xs)))).ravel()
    py = (rows[:, None] + 0.008 * rng.standard_normal((len(rows), len(xs)))).ravel()
    keep = rng.random(len(px)) > 0.06  # a few seeds did not emerge
    px, py = px[keep], py[keep]
    n_plants = len(px)
    if n_plants == 0:
        return [], 0
    growth = np.clip(params.growth_stage + 0.08 * rng.standard_normal(n_plants), 0.0, 1.0)
    size = (0.03 + 0.12 * growth) * np.exp(0.12 * rng.standard_normal(n_plants))
    n_leaves = rng.integers(6, 13, n_plants)
    plant, rank = _per_plant(n_leaves)
    young = rank / np.repeat(n_leaves - 1, n_leaves)  # 0 = oldest (outer) .. 1 = youngest (inner)
    n = len(plant)

    azimuth = rng.uniform(0, 2 * np.pi, n_plants)[plant] + np.deg2rad(137.5) * rank + 0.2 * rng.standard_normal(n)
    fwd, up = _horizontal_frames(n, rng, azimuth, roll_std=0.15)
    length = size[plant] * (1.0 - 0.45 * young**1.5) * rng.uniform(0.85, 1.15, n)
    centre = np.column_stack([px, py, hf(px, py) + 0.004])
    base = centre[plant] + 0.004 * fwd
    petiole = rng.uniform(0.2, 0.35, n)
    sh = _sheets(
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
    plant_colour = _pick(_BEET, n_plants, rng, 0.1)
    colour = _jitter(plant_colour[plant], rng, 0.06) * (1.0 + 0.15 * young)[:, None]
    pet_colour = _jitter(np.tile([0.2, 0.3, 0.12], (n, 1)), rng, 0.1)
    alb = _leaf_texture(colour, sh, rng, tip=-0.1, petiole=petiole, petiole_colour=pet_colour)
    return [_sheet_part(sh, 1, alb, plant, 0.15)], n_plants


def _keep_above_soil(sh: _Sheets, hf: _Heightfield, clearance: float = 0.002) -> None:
    """Flatten drooping leaf tips onto the soil instead of letting them pierce it."""
    v = sh.vertices
    ground = hf(v[..., 0], v[..., 1]) + clearance
    v[..., 2] = np.maximum(v[..., 2], ground)


def _weeds(
    params: SceneParams, length_m: float, hf: _Heightfield, rng: np.random.Generator, first_id: int
) -> list[_Part]:
    """Weeds of three growth forms at ``weed_density`` per m^2, uniformly placed (also inside rows).

    Sizes and greens overlap the crop's on purpose: in SB20 weeds are told apart by shape and
    position, not by colour.
    """
    area = (length_m + 2.0) * 2 * _SOIL_Y
    count = rng.poisson(params.weed_density * area)
    if count == 0:
        return []
    xy = _uniform_xy(count, length_m, rng, margin=0.02)
    ground = np.column_stack([xy, hf(xy[:, 0], xy[:, 1]) + 0.003])
    species = rng.choice(3, count, p=[0.35, 0.4, 0.25])
    ids = first_id + np.arange(count)
    size = np.exp(0.35 * rng.standard_normal(count)) * (0.6 + 0.6 * params.growth_stage)
    parts: list[_Part] = []
    for kind, fn in enumerate((_grass, _broadleaf, _clover)):
        sel = species == kind
        if sel.any():
            parts += fn(ground[sel], size[sel], ids[sel], hf, rng)
    return parts


def _per_plant(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Expand per-plant counts to (plant index, rank within plant) per organ."""
    plant = np.repeat(np.arange(len(counts)), counts)
    rank = np.arange(len(plant)) - np.repeat(np.cumsum(counts) - counts, counts)
    return plant, rank


def _grass(
    ground: np.ndarray, size: np.ndarray, ids: np.ndarray, hf: _Heightfield, rng: np.random.Generator
) -> list[_Part]:
    """Grass-like weeds: tufts of thin, arching, twisting blades."""
    plant, _ = _per_plant(rng.integers(3, 10, len(ground)))
    n = len(plant)
    fwd, up = _horizontal_frames(n, rng, roll_std=0.3)
    base = ground[plant] + 0.003 * fwd
    sh = _sheets(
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
    colour = _jitter(_pick(_GRASS, len(ground), rng, 0.1)[plant], rng, 0.05)
    return [_sheet_part(sh, 2, _leaf_texture(colour, sh, rng, midrib=1.05, tip=0.2), ids[plant], 0.1)]


def _broadleaf(
    ground: np.ndarray, size: np.ndarray, ids: np.ndarray, hf: _Heightfield, rng: np.random.Generator
) -> list[_Part]:
    """Broadleaf rosette weeds (chenopodium/amaranth-like): few ovate to diamond leaves, low."""
    counts = rng.integers(4, 11, len(ground))
    plant, rank = _per_plant(counts)
    n = len(plant)
    young = rank / np.repeat(counts - 1, counts)
    az = rng.uniform(0, 2 * np.pi, len(ground))[plant] + np.deg2rad(137.5) * rank
    fwd, up = _horizontal_frames(n, rng, az, roll_std=0.2)
    length = 0.045 * size[plant] * (1.0 - 0.4 * young) * rng.uniform(0.8, 1.2, n)
    sh = _sheets(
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
    colour = _jitter(_pick(_BROADLEAF, len(ground), rng, 0.12)[plant], rng, 0.05)
    alb = _leaf_texture(colour, sh, rng, midrib=1.1)
    return [_sheet_part(sh, 2, alb, ids[plant], 0.1)]


def _clover(
    ground: np.ndarray, size: np.ndarray, ids: np.ndarray, hf: _Heightfield, rng: np.random.Generator
) -> list[_Part]:
    """Clover-like weeds: stalks, each ending in three round leaflets with a pale chevron band."""
    plant, _ = _per_plant(rng.integers(2, 7, len(ground)))
    n_stalk = len(plant)
    az = rng.uniform(0, 2 * np.pi, n_stalk)
    reach = 0.035 * size[plant] * rng.uniform(0.6, 1.3, n_stalk)
    lift = reach * rng.uniform(0.4, 1.0, n_stalk)
    s = np.linspace(0, 1, 5)[None, :, None]
    dirn = np.stack([np.cos(az), np.sin(az), np.zeros(n_stalk)], -1)[:, None]
    path = ground[plant][:, None] + s * reach[:, None, None] * dirn + (np.sin(s * np.pi / 2) * lift[:, None, None]) * _Z
    sv, sf = _tubes(path, 0.0008, 4)
    colour_plant = _pick(_CLOVER, len(ground), rng, 0.1)
    stalks = _part(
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
    fwd, up = _horizontal_frames(n, rng, leaf_az, roll_std=0.2)
    length = 0.013 * size[plant][stalk] * rng.uniform(0.8, 1.2, n)
    sh = _sheets(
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
    alb = _leaf_texture(colour, sh, rng, midrib=1.0).reshape(n, -1, 3)
    band = (np.abs(sh.s - 0.55 + 0.2 * np.abs(sh.t)) < 0.08) & (rng.random(n) < 0.6)[:, None]
    alb = np.where(band[..., None], alb * 1.6 + 0.03, alb).reshape(-1, 3)
    return [stalks, _sheet_part(sh, 2, alb, ids[plant][stalk], 0.1)]


# ----------------------------------------------------------------------------------------------
# Glasshouse (BUP20-like): pipe rails, pepper plants, fruit, clutter, next row
# ----------------------------------------------------------------------------------------------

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


def _glasshouse_parts(params: SceneParams, length_m: float, rng: np.random.Generator) -> list[_Part]:
    parts = [_floor(length_m, rng), _rails(length_m), _growing_media(length_m, rng)]
    stems = _pepper_stems(length_m, rng)
    parts.append(_stem_part(stems))
    parts.append(_pepper_leaves(stems, rng))
    fruit_parts, _ = _peppers(params, stems, rng, first_id=int(stems.plant.max()) + 1 if len(stems.plant) else 0)
    parts += fruit_parts
    parts += _clutter(params, length_m, stems, rng)
    parts += _next_row(params, length_m, rng)
    return parts


def _floor(length_m: float, rng: np.random.Generator) -> _Part:
    """White plastic floor film with wrinkles (visible when the trolley looks down or far)."""
    cell = 0.05
    nx, ny = int(np.ceil((length_m + 2) / cell)) + 1, int(np.ceil(2.8 / cell)) + 1
    X, Y = np.meshgrid(-1 + cell * np.arange(nx), -0.6 + cell * np.arange(ny), indexing="ij")
    Z = 0.006 * _smooth_noise((nx, ny), 2.0, rng)
    faces = _grid_faces(nx, ny, 1)
    alb = np.array([0.55, 0.55, 0.52]) * np.exp(0.06 * rng.standard_normal((len(faces), 1)))
    return _part(np.stack([X, Y, Z], -1), faces, 0, alb, -1, 0.3)


def _rails(length_m: float) -> _Part:
    """Two heating pipes (51 mm) the trolley runs on, near y = 0."""
    x = np.linspace(-1.0, length_m + 1.0, 2)
    paths = np.stack([np.stack([x, np.full(2, y), np.full(2, 0.09)], -1) for y in (-0.22, 0.22)])
    v, f = _tubes(paths, 0.0255, 16)
    return _part(v, f, 0, np.array([0.4, 0.4, 0.42]), -1, 0.6)


def _pepper_stems(length_m: float, rng: np.random.Generator) -> _Stems:
    """Plants every 0.35-0.5 m, trained as 1-3 leaning stems (V-system) from a slab at z = 0.3 m."""
    xs = np.cumsum(rng.uniform(0.35, 0.5, int((length_m + 2.0) / 0.35) + 2)) - 1.0
    xs = xs[xs < length_m + 1.0]
    n_stems = rng.choice([1, 2, 3], len(xs), p=[0.2, 0.7, 0.1])
    plant, rank = _per_plant(n_stems)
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


def _stem_part(stems: _Stems) -> _Part:
    m = stems.path.shape[1]
    radius = np.linspace(0.008, 0.004, m)[None].repeat(len(stems.plant), 0)
    v, f = _tubes(stems.path, radius, 8)
    t1 = len(f) // len(stems.plant)
    return _part(v, f, 0, np.array([0.1, 0.2, 0.06]), np.repeat(stems.plant, t1), 0.1)


def _on_stem(stems: _Stems, stem: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Points on given stems at given heights (linear interpolation along the polyline)."""
    p = stems.path[stem]
    z0, z1 = p[:, 0, 2], p[:, -1, 2]
    f = np.clip((z - z0) / (z1 - z0), 0, 1) * (p.shape[1] - 1)
    i = np.minimum(f.astype(int), p.shape[1] - 2)
    w = (f - i)[:, None]
    idx = np.arange(len(stem))
    return p[idx, i] * (1 - w) + p[idx, i + 1] * w


def _pepper_leaves(stems: _Stems, rng: np.random.Generator) -> _Part:
    """A dense canopy: ovate, drooping, rolled leaves every ~2 cm of stem, many on short side shoots
    (bases up to ~6 cm from the stem), so the near row hides most of what lies behind it."""
    counts = np.maximum(((stems.top - 0.35) / rng.uniform(0.01, 0.014, len(stems.top))).astype(int), 1)
    stem, _ = _per_plant(counts)
    n = len(stem)
    z = rng.uniform(0.35, stems.top[stem] - 0.02)
    fwd, up = _horizontal_frames(n, rng, roll_std=0.8)
    shoot = rng.uniform(0.0, 0.07, n) * (rng.random(n) < 0.6)
    base = _on_stem(stems, stem, z) + (0.006 + shoot)[:, None] * fwd - (0.3 * shoot)[:, None] * _Z
    youth = np.clip((z - (stems.top[stem] - 0.35)) / 0.35, 0, 1)  # 1 at the growing tip
    length = rng.uniform(0.12, 0.22, n) * (1.0 - 0.45 * youth)
    sh = _sheets(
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
    colour = _pick(_LEAF, n, rng, 0.12) * (1.0 + 0.35 * youth)[:, None]
    old = rng.random(n) < 0.04
    colour[old] = _pick([[0.2, 0.24, 0.05], [0.15, 0.2, 0.04]], int(old.sum()), rng)
    alb = _leaf_texture(colour, sh, rng, midrib=1.2, grain=0.05)
    return _sheet_part(sh, 0, alb, stems.plant[stem], 0.25)


def _growing_media(length_m: float, rng: np.random.Generator) -> _Part:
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
    v, f = _boxes(centre, rot, half)
    colour = np.vstack([_pick([[0.6, 0.6, 0.58], [0.55, 0.56, 0.55]], n, rng, 0.05), [[0.25, 0.25, 0.26]]])
    return _part(v, f, 0, np.repeat(colour, 12, 0), -1, 0.3)


def _pepper_blobs(
    n: int, rng: np.random.Generator, n_theta: int = 14, n_phi: int = 16
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pepper-shaped local grids (top at +z): blocky, 3-4 lobed, tapered, dimpled where the stalk sits.

    Returns local vertices [n, nt, nphi+1, 3], per-vertex theta and phi (for ripeness patterns).
    """
    theta, phi = _sphere_grid(n_theta, n_phi)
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
    green = _pick(_FRUIT["green"], n, rng, 0.1)
    ripe = np.select(
        [(kind == 1)[:, None], (kind == 2)[:, None]],
        [_pick(_FRUIT["yellow"], n, rng, 0.1), _pick(_FRUIT["orange"], n, rng, 0.1)],
        _pick(_FRUIT["red"], n, rng, 0.1),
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
    return (alb * shine).reshape(-1, 3)


def _peppers(params: SceneParams, stems: _Stems, rng: np.random.Generator, first_id: int) -> tuple[list[_Part], int]:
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
    spin = _rotations(np.column_stack([np.zeros((n, 2)), rng.uniform(0, 2 * np.pi, n)]))
    rot = _rotations(np.column_stack([tilt * -np.sin(az), tilt * np.cos(az), np.zeros(n)])) @ spin
    reach = rng.uniform(0.04, 0.09, n)
    attach = node + reach[:, None] * out - np.array([0, 0, 0.025])
    centre = attach - (rot @ np.array([0.0, 0.0, 1.0])) * (0.7 * rz)[:, None]
    verts = _place(local, centre, rot)
    faces = _grid_faces(local.shape[1], local.shape[2], n)
    ids = first_id + np.arange(n)
    alb = _fruit_albedo(n, faces, theta, phi, rng)
    t1 = len(faces) // n
    fruit = _part(verts, faces, 1, alb, np.repeat(ids, t1), 0.7)
    s = np.linspace(0, 1, 5)[None, :, None]
    ped_path = node[:, None] * (1 - s) + attach[:, None] * s + (0.012 * np.sin(np.pi * s)) * _Z
    pv, pf = _tubes(ped_path, 0.004, 6)
    ped = _part(pv, pf, 0, np.array([0.09, 0.2, 0.05]), np.repeat(stems.plant[stem], len(pf) // n), 0.2)
    return [fruit, ped], first_id + n


def _clutter(params: SceneParams, length_m: float, stems: _Stems, rng: np.random.Generator) -> list[_Part]:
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


def _strings(stems: _Stems, rng: np.random.Generator, fraction: float) -> _Part | None:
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
    v, f = _tubes(on, 0.0012, 4)
    colour = _pick([[0.6, 0.58, 0.5], [0.5, 0.45, 0.3], [0.55, 0.55, 0.55]], len(sel), rng, 0.08)
    return _part(v, f, 0, np.repeat(colour, len(f) // len(sel), 0), -1, 0.1)


def _clips(stems: _Stems, rng: np.random.Generator, c: float) -> _Part | None:
    """Plastic truss clips: small coloured rings around the stem (red and yellow ones mimic fruit)."""
    counts = rng.poisson(2.0 * c, len(stems.top))
    stem, _ = _per_plant(counts)
    n = len(stem)
    if n == 0:
        return None
    z = rng.uniform(0.5, stems.top[stem])
    centre = _on_stem(stems, stem, z)
    ang = np.linspace(0, 2 * np.pi, 13)[None, :, None]
    r = rng.uniform(0.012, 0.02, n)[:, None, None]
    path = centre[:, None] + r * (np.cos(ang) * [1, 0, 0] + np.sin(ang) * [0, 1, 0]) + 0.004 * np.sin(3 * ang) * _Z
    v, f = _tubes(path, rng.uniform(0.0025, 0.004, n), 6)
    colour = _pick([[0.55, 0.04, 0.03], [0.7, 0.5, 0.03], [0.1, 0.3, 0.08], [0.7, 0.7, 0.68]], n, rng, 0.08)
    return _part(v, f, 0, np.repeat(colour, len(f) // n, 0), -1, 0.5)


def _tapes(n: int, length_m: float, rng: np.random.Generator) -> _Part | None:
    """Hanging, twisting tape strips (red/yellow/white/blue) between the camera and the plants."""
    if n == 0:
        return None
    top = np.stack([rng.uniform(-1, length_m + 1, n), rng.uniform(0.42, 0.75, n), rng.uniform(0.9, 2.1, n)], -1)
    down = _unit(np.column_stack([0.2 * rng.standard_normal((n, 2)), -np.ones(n)]))
    up_hint = _unit(
        np.cross(down, np.column_stack([np.cos(a := rng.uniform(0, 2 * np.pi, n)), np.sin(a), np.zeros(n)]))
    )
    sh = _sheets(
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
    colour = _pick([[0.55, 0.04, 0.03], [0.7, 0.5, 0.03], [0.7, 0.7, 0.68], [0.03, 0.1, 0.5]], n, rng, 0.08)
    return _sheet_part(sh, 0, _leaf_texture(colour, sh, rng, midrib=1.0, grain=0.03), np.full(n, -1), 0.5)


def _labels(n: int, length_m: float, rng: np.random.Generator) -> _Part | None:
    """Plant labels and row tags: small flat coloured cards roughly facing the aisle."""
    if n == 0:
        return None
    centre = np.stack([rng.uniform(-1, length_m + 1, n), rng.uniform(0.45, 0.6, n), rng.uniform(0.5, 1.7, n)], -1)
    rot = _rotations(
        np.column_stack([0.3 * rng.standard_normal(n), 0.2 * rng.standard_normal(n), 0.4 * rng.standard_normal(n)])
    )
    half = np.column_stack([rng.uniform(0.02, 0.05, n), np.full(n, 0.0008), rng.uniform(0.01, 0.03, n)])
    v, f = _boxes(centre, rot, half)
    colour = _pick([[0.75, 0.75, 0.72], [0.7, 0.5, 0.03], [0.6, 0.06, 0.04], [0.65, 0.25, 0.02]], n, rng, 0.05)
    return _part(v, f, 0, np.repeat(colour, 12, 0), -1, 0.3)


def _traps(n: int, length_m: float, rng: np.random.Generator) -> _Part | None:
    """Yellow (and some blue) sticky insect traps, speckled with caught insects."""
    if n == 0:
        return None
    top = np.stack([rng.uniform(-1, length_m + 1, n), rng.uniform(0.4, 0.55, n), rng.uniform(1.1, 2.0, n)], -1)
    fwd = np.tile([0.0, 0.0, -1.0], (n, 1))
    face = np.column_stack([0.3 * rng.standard_normal(n), -np.ones(n), np.zeros(n)])
    up = _unit(face)
    sh = _sheets(top, fwd, up, rng.uniform(0.2, 0.25, n), 0.1, profile=(0.0, 0.0), n_along=13, n_across=6)
    colour = _pick([[0.72, 0.6, 0.02], [0.72, 0.6, 0.02], [0.05, 0.15, 0.55]], n, rng, 0.05)
    alb = _leaf_texture(colour, sh, rng, midrib=1.0, grain=0.03)
    dots = rng.random(len(alb)) < 0.06
    alb[dots] *= 0.15
    return _sheet_part(sh, 0, alb, np.full(n, -1), 0.35)


def _next_row(params: SceneParams, length_m: float, rng: np.random.Generator) -> list[_Part]:
    """The next row at y ~ 1.6 m: a mottled foliage wall with loose leaves and a few fruit before it."""
    cell = 0.03
    nx, nz = int(np.ceil((length_m + 2) / cell)) + 1, int(np.ceil(2.6 / cell)) + 1
    X, Z = np.meshgrid(-1 + cell * np.arange(nx), cell * np.arange(nz), indexing="ij")
    Y = _NEXT_ROW_Y + 0.08 * _smooth_noise((nx, nz), 3.0, rng) + 0.03 * _smooth_noise((nx, nz), 0.8, rng)
    faces = _grid_faces(nx, nz, 1)
    lit = _smooth_noise((nx, nz), 1.2, rng).ravel()[faces].mean(1)
    colour = (
        np.array([0.03, 0.09, 0.02]) * np.exp(0.35 * np.tanh(lit) + 0.1 * rng.standard_normal((len(faces),)))[:, None]
    )
    wall = _part(np.stack([X, Y, Z], -1), faces, 0, colour, -1, 0.05)

    n = rng.poisson(70.0 * (length_m + 2) * 2.2)
    base = np.stack([rng.uniform(-1, length_m + 1, n), rng.uniform(1.3, 1.6, n), rng.uniform(0.3, 2.3, n)], -1)
    fwd, up = _horizontal_frames(n, rng, roll_std=0.9)
    length = rng.uniform(0.1, 0.2, n)
    sh = _sheets(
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
    leaves = _sheet_part(sh, 0, _leaf_texture(_pick(_LEAF, n, rng, 0.15), sh, rng, midrib=1.15), np.full(n, -1), 0.2)

    parts = [wall, leaves]
    nf = rng.poisson(0.25 * params.fruit_per_plant * (length_m + 2))
    if nf:
        local, theta, phi = _pepper_blobs(nf, rng, 10, 12)
        centre = np.stack(
            [rng.uniform(-1, length_m + 1, nf), rng.uniform(1.4, 1.52, nf), rng.uniform(0.5, 1.7, nf)], -1
        )
        rot = _rotations(np.column_stack([0.3 * rng.standard_normal((nf, 2)), rng.uniform(0, 2 * np.pi, nf)]))
        faces_f = _grid_faces(local.shape[1], local.shape[2], nf)
        alb = _fruit_albedo(nf, faces_f, theta, phi, rng)
        ids = 1_000_000 + np.arange(nf)  # far-row fruit: ids that never collide with the near row's
        parts.append(_part(_place(local, centre, rot), faces_f, 1, alb, np.repeat(ids, len(faces_f) // nf), 0.7))
    return parts
