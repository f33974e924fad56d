"""Procedural scenes for the simulator: an SB20-like sugar-beet field and a BUP20-like pepper row.

A scene is one static triangle soup in world metres (x = driving direction, y = left, z = up; the
robot drives from x = 0 to x = ``length_m`` at y = 0) with per-triangle class, albedo, instance and
gloss. Keeping it as plain numpy arrays makes it cheap to rebuild from a seed, to pickle into worker
processes and to hash; the Embree acceleration structure is derived data, built lazily on first use
and never pickled.

This module holds the container and the public entry point :func:`build_scene`; the mesh
primitives live in :mod:`stages.simulate.primitives` and the two presets in
:mod:`stages.simulate.field` and :mod:`stages.simulate.glasshouse`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np

from stages.simulate.config import FieldParams, SceneParams
from stages.simulate.field import field_parts
from stages.simulate.glasshouse import glasshouse_parts
from stages.simulate.primitives import Part

if TYPE_CHECKING:  # open3d is imported lazily: building or pickling a scene must not need it
    import open3d as o3d

FIELD_CLASSES = ["background", "crop", "weed"]
GLASSHOUSE_CLASSES = ["background", "fruit"]
CLASS_NAMES: dict[str, list[str]] = {"field": FIELD_CLASSES, "glasshouse": GLASSHOUSE_CLASSES}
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
        return cast(T, self._derived[key])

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


def build_scene(
    preset: str, params: SceneParams, field_params: FieldParams, length_m: float, rng: np.random.Generator
) -> Scene:
    """Build the scene of one recording; the same rng state always gives the same arrays.

    The scene covers one metre beyond either end of the drive so that the camera's footprint never
    runs off the modelled world at the start or end of a recording.
    """
    if preset not in CLASS_NAMES:
        raise ValueError(f"unknown scene preset {preset!r}; choose one of {sorted(CLASS_NAMES)}")
    if not length_m > 0:
        raise ValueError(f"length_m must be positive, got {length_m}")
    parts = field_parts(field_params, length_m, rng) if preset == "field" else glasshouse_parts(params, length_m, rng)
    return _assemble(parts, CLASS_NAMES[preset], preset)


def _assemble(parts: list[Part], class_names: list[str], preset: str) -> Scene:
    """Concatenate the non-empty parts into one scene, shifting each part's vertex indices."""
    parts = [p for p in parts if len(p.triangles)]
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    return Scene(
        vertices=np.concatenate([p.vertices for p in parts]).astype(np.float32),
        triangles=np.concatenate([p.triangles + o for p, o in zip(parts, offsets, strict=True)]).astype(np.int32),
        triangle_class=np.concatenate([p.cls for p in parts]),
        triangle_albedo=np.concatenate([p.albedo for p in parts]).astype(np.float32),
        triangle_instance=np.concatenate([p.instance for p in parts]),
        class_names=list(class_names),
        triangle_gloss=np.concatenate([p.gloss for p in parts]),
        preset=preset,
    )
