"""The annotations of a published data set: ``<NAME>.json`` (COCO polygons) and ``<NAME>.yaml`` (image sets).

Classes follow the paper, not the COCO file: SB20 trains as background, crop, weed and BUP20 as background and
sweet pepper, so a category is mapped by its ``supercategory`` (or its ``name``) onto the class list; SB20's
``unknown`` super category is no class of its own but ignore (255, neither trained nor scored) or, as the
authors' code does, background (``extract.unknown``). The yaml's own statistics (class weights, image mean and
std) are kept as the authors' values, so that a training can use them instead of croptrail's.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import yaml
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from stages.extract.config import PRESET_CLASSES
from stages.extract.errors import ExtractError

#: class id an ``unknown`` polygon is painted with before the ``extract.unknown`` choice maps it (255 or 0)
UNKNOWN = 254
#: super categories that name the background itself
BACKGROUND_NAMES = ("background", "bg")
#: the yaml's top-level keys kept as the authors' values in raw.zarr (attr ``published``)
PUBLISHED_KEYS = ("class_ids", "class_labels", "class_num", "class_weights", "img_mu", "img_std", "img_size")

Polygons = list[tuple[int, list[NDArray[np.float64]]]]


@dataclass(frozen=True)
class CocoImage:
    id: int
    file_name: str
    path: str | None


@dataclass
class CocoIndex:
    """The COCO images, their polygons as (class id, [N,2] points) per image id, and the class list."""

    class_names: list[str]
    images: list[CocoImage]
    polygons: dict[int, Polygons] = field(default_factory=dict)
    image_sets: dict[str, set[int]] = field(default_factory=dict)
    #: the yaml's own statistics, with ``class_weights`` mapped onto ``class_names`` (None where they do not map)
    published: dict[str, Any] = field(default_factory=dict)
    #: COCO category names per super category that became ignore / background (``unknown``)
    unknown_categories: list[str] = field(default_factory=list)


#: Polygon coordinates beyond this (px) are corruption, not annotations (and would overflow int32 when drawn).
_MAX_COORDINATE = 1e6
_Coordinate = Annotated[float, Field(ge=-_MAX_COORDINATE, le=_MAX_COORDINATE, allow_inf_nan=False)]


class _Coco(BaseModel):
    """The COCO fields croptrail reads (others are ignored); checked before use, so a malformed file is named."""

    model_config = ConfigDict(extra="ignore")

    class Image(BaseModel):
        model_config = ConfigDict(extra="ignore")
        id: int
        file_name: str
        path: str | None = None

    class Category(BaseModel):
        model_config = ConfigDict(extra="ignore")
        id: int
        name: str
        supercategory: str | None = None

    class Annotation(BaseModel):
        model_config = ConfigDict(extra="ignore")
        image_id: int
        category_id: int
        segmentation: list[list[_Coordinate]] | dict[str, Any] | None = None  # polygons, or RLE (crowd; unused)

    images: list[Image]
    annotations: list[Annotation]
    categories: list[Category]


def _first_problem(exc: ValidationError) -> str:
    error = exc.errors()[0]
    where = ".".join(str(part) for part in error["loc"]) or "the top level"
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{where}: {error['msg']}{more}"


def is_unknown(name: str) -> bool:
    return name.strip().lower() == "unknown"


def read_coco(root: Path, class_names: Sequence[str] | None, preset: str | None = None) -> CocoIndex:
    """Classes: ``class_names`` if given, else the preset's, else background + the super categories; ``unknown``
    (unless named in ``class_names``) is painted :data:`UNKNOWN`, which the import maps after ``extract.unknown``."""
    coco_path, sets_path = root / f"{root.name}.json", root / f"{root.name}.yaml"
    try:
        raw_coco = json.loads(coco_path.read_text())
        sets_raw: Any = yaml.safe_load(sets_path.read_text())
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise ExtractError(f"cannot read the annotations of {root}: {exc}") from None
    if not isinstance(raw_coco, dict):
        raise ExtractError(
            f"{coco_path} is not COCO json: its top level is a {type(raw_coco).__name__}, not an object."
        )
    for key in ("images", "annotations", "categories"):
        if key not in raw_coco:
            raise ExtractError(f"{coco_path} is not COCO json: it has no '{key}' list.")
    try:
        coco = _Coco.model_validate(raw_coco)
    except ValidationError as exc:
        raise ExtractError(f"{coco_path} is not COCO json croptrail can read: {_first_problem(exc)}.") from None
    names, category_class = _classes(coco, coco_path, class_names, preset)
    index = CocoIndex(
        class_names=names,
        images=[CocoImage(img.id, img.file_name, img.path) for img in coco.images],
        unknown_categories=sorted(c.name for c in coco.categories if category_class.get(c.id) == UNKNOWN),
    )
    known = {img.id for img in coco.images}
    for number, ann in enumerate(coco.annotations):
        if ann.image_id not in known or not isinstance(ann.segmentation, list):
            continue  # RLE (crowd) regions are not used by BUP20/SB20
        if ann.category_id not in category_class:
            raise ExtractError(
                f"{coco_path}: annotation {number} has category_id {ann.category_id}, which no category has "
                f"(categories: {sorted(category_class)})."
            )
        odd = [len(ring) for ring in ann.segmentation if len(ring) % 2]
        if odd:
            raise ExtractError(
                f"{coco_path}: annotation {number} has a polygon of {odd[0]} coordinates; COCO polygons are x, y pairs."
            )
        rings = [np.asarray(ring, dtype=np.float64).reshape(-1, 2) for ring in ann.segmentation if len(ring) >= 6]
        index.polygons.setdefault(ann.image_id, []).append((category_class[ann.category_id], rings))
    index.image_sets = _image_sets(sets_raw, sets_path)
    index.published = _published(sets_raw, sets_path, names, coco, category_class)
    return index


def _classes(
    coco: _Coco, coco_path: Path, class_names: Sequence[str] | None, preset: str | None
) -> tuple[list[str], dict[int, int]]:
    """The class list and each category's class id (:data:`UNKNOWN` for ``unknown``)."""
    categories = sorted(coco.categories, key=lambda c: c.id)
    supers = [c.supercategory or c.name for c in categories]
    preset_names = PRESET_CLASSES.get(preset or "")
    if class_names:
        names, source = list(class_names), "extract.class_names"
    elif preset_names:
        names, source = list(preset_names), f"the {preset} preset's classes"
    else:
        extra = [s for s in supers if not is_unknown(s) and s.lower() not in BACKGROUND_NAMES]
        names, source = ["background", *dict.fromkeys(extra)], "the COCO super categories"
    if len(names) >= UNKNOWN:
        raise ExtractError(f"{coco_path} has {len(names)} classes; label maps hold at most {UNKNOWN - 1} (uint8).")
    category_class: dict[int, int] = {}
    for category in categories:
        sup = category.supercategory or category.name
        if sup in names:
            category_class[category.id] = names.index(sup)
        elif category.name in names:
            category_class[category.id] = names.index(category.name)
        elif is_unknown(sup) or is_unknown(category.name):
            category_class[category.id] = UNKNOWN
        elif sup.lower() in BACKGROUND_NAMES:
            category_class[category.id] = 0
        elif preset_names and not class_names and len(names) == 2:
            category_class[category.id] = 1  # one foreground class (glasshouse: BUP20's sweet peppers are its fruit)
        else:
            raise ExtractError(
                f"{coco_path}: category {category.name!r} (super category {sup!r}) is not in {source} {names}. "
                "Set params extract.class_names to the classes to train (e.g. [background, crop, weed] for SB20), "
                "or use --preset field (SB20) / --preset glasshouse (BUP20)."
            )
    return names, category_class


def _image_sets(sets: Any, path: Path) -> dict[str, set[int]]:
    """``image_sets: {name: [COCO image ids]}`` (or the sets at the top level); entries that are not lists are
    other metadata and ignored. Empty items (``valid:`` with a lone ``-``, YAML ``[null]``: the real SB20 subset)
    mean "no image"; an id of another type is an error."""
    if sets is None:
        return {}
    image_sets = sets.get("image_sets", sets) if isinstance(sets, dict) else None
    if not isinstance(image_sets, dict):
        raise ExtractError(
            f"{path} should map image set names to lists of COCO image ids; it holds {type(sets).__name__}."
        )
    out: dict[str, set[int]] = {}
    for name, ids in image_sets.items():
        if ids is None:
            ids = []
        if not isinstance(ids, list):
            continue
        ids = [i for i in ids if i is not None]
        bad = [i for i in ids if isinstance(i, bool) or not isinstance(i, int)]
        if bad:
            raise ExtractError(
                f"{path}: image set {name!r} holds {bad[0]!r} ({type(bad[0]).__name__}); image sets list COCO image "
                "ids (integers, the 'id' of the COCO file's images). Fix that entry."
            )
        out[str(name)] = set(ids)
    return out


def _jsonable(value: Any) -> Any:
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError):
        return None


def _published(sets: Any, path: Path, names: list[str], coco: _Coco, category_class: dict[int, int]) -> dict[str, Any]:
    """The authors' statistics from the yaml (SB20: ``super_categories.weights`` = 1/ln(1.02 + f), ``img_mu``,
    ``img_std``), with the weights mapped onto ``names`` through the super categories that became each class."""
    if not isinstance(sets, dict):
        return {}
    out: dict[str, Any] = {"file": path.name}
    for key in PUBLISHED_KEYS:
        if key in sets and (value := _jsonable(sets[key])) is not None:
            out[key] = value
    supers_yaml = sets.get("super_categories")
    if isinstance(supers_yaml, dict):
        kept = {k: _jsonable(v) for k, v in supers_yaml.items() if k in ("names", "weights")}
        out["super_categories"] = kept
        weights = _mapped_weights(kept.get("names"), kept.get("weights"), names, coco, category_class)
        if weights is not None:
            out["weights"] = weights
    return out


def _mapped_weights(
    yaml_names: Any, yaml_weights: Any, names: list[str], coco: _Coco, category_class: dict[int, int]
) -> list[float] | None:
    if not isinstance(yaml_names, list) or not isinstance(yaml_weights, list) or len(yaml_names) != len(yaml_weights):
        return None
    try:
        weight_of = {str(n): float(w) for n, w in zip(yaml_names, yaml_weights, strict=True)}
    except (TypeError, ValueError):
        return None
    sources: list[set[str]] = [{n} for n in names]
    sources[0] |= set(BACKGROUND_NAMES)
    for category in coco.categories:
        k = category_class.get(category.id)
        if k is not None and k < len(names):
            sources[k].add(category.supercategory or category.name)
    out = []
    for k in range(len(names)):
        found = {weight_of[s] for s in sources[k] if s in weight_of}
        if len(found) != 1:
            return None  # no weight, or several super categories with different weights in one class
        out.append(found.pop())
    return out
