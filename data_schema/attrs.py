"""Reading and writing the JSON attributes of a store's groups as typed models.

Every store kind has frozen dataclass models of its root and group attributes (``RawAttrs``,
``PosesAttrs``, ``SpacingAttrs``, ``RegistrationAttrs``, ...). They exist so that the names, types and
optional-ness of the attributes live in one place: stages build a model and pass it to the writer, and
readers get a model instead of indexing a dict by string key. This module holds what they share: the
:class:`AttrsModel` protocol the writer accepts, and the checked accessors ``from_attrs`` is built from,
which turn a missing or mistyped attribute into a :class:`StoreError` naming the group, the attribute and
the stage to re-run (never a ``KeyError`` or ``TypeError`` from deep inside a stage).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from data_schema.errors import StoreError

#: A matrix as JSON stores it: a list of rows.
Matrix = list[list[float]]


@runtime_checkable
class AttrsModel(Protocol):
    """Anything the store writer accepts as attributes: it turns itself into the JSON mapping to store."""

    def to_attrs(self) -> dict[str, Any]: ...


def as_attrs(attrs: Mapping[str, Any] | AttrsModel | None) -> dict[str, Any]:
    """The JSON-ready mapping of a model or a plain mapping (numpy values and paths made plain)."""
    if attrs is None:
        return {}
    values: dict[str, Any] = jsonable(attrs.to_attrs() if isinstance(attrs, AttrsModel) else dict(attrs))
    return values


def jsonable(value: Any) -> Any:
    """Attributes are JSON: turn numpy values and paths into plain Python."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def extra_attrs(attrs: Mapping[str, Any], known: Sequence[str]) -> dict[str, Any]:
    """The attributes a model does not name, in stored order (kept so that a round trip loses nothing)."""
    return {str(k): v for k, v in attrs.items() if k not in known}


def put(out: dict[str, Any], key: str, value: Any) -> None:
    """Set ``out[key]`` unless ``value`` is None: optional attributes are left out rather than stored as null."""
    if value is not None:
        out[key] = value


class AttrReader:
    """Checked access to one group's attributes; every failure names ``where``, the attribute and ``stage``."""

    def __init__(self, attrs: Mapping[str, Any], where: str, stage: str):
        self.attrs = attrs
        self.where = where
        self.stage = stage

    def has(self, key: str) -> bool:
        return key in self.attrs

    def fail(self, key: str, problem: str) -> StoreError:
        return StoreError(
            f"{self.where}: the attribute {key!r} {problem}; the store is damaged or from another tool. "
            f"Re-run `{self.stage}`."
        )

    def _get(self, key: str, required: bool) -> Any:
        if key not in self.attrs:
            if required:
                raise self.fail(key, "is missing")
            return None
        return self.attrs[key]

    def any(self, key: str, required: bool = True) -> Any:
        return self._get(key, required)

    def string(self, key: str, required: bool = True) -> str | None:
        value = self._get(key, required)
        if value is None:
            return None
        if not isinstance(value, str):
            raise self.fail(key, f"should be a string, not {value!r}")
        return value

    def integer(self, key: str, required: bool = True) -> int | None:
        value = self._get(key, required)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"should be an integer, not {value!r}")
        return int(value)

    def boolean(self, key: str, required: bool = True) -> bool | None:
        value = self._get(key, required)
        if value is None:
            return None
        if not isinstance(value, bool):
            raise self.fail(key, f"should be true or false, not {value!r}")
        return value

    def strings(self, key: str, required: bool = True) -> list[str] | None:
        value = self._get(key, required)
        if value is None:
            return None
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self.fail(key, f"should be a list of strings, not {value!r}")
        return list(value)

    def integers(self, key: str, length: int | None = None, required: bool = True) -> list[int] | None:
        value = self._get(key, required)
        if value is None:
            return None
        ok = isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        if not ok or (length is not None and len(value) != length):
            size = f"{length} " if length is not None else ""
            raise self.fail(key, f"should be a list of {size}integers, not {value!r}")
        return list(value)

    def numbers(self, key: str, required: bool = True) -> list[float] | None:
        value = self._get(key, required)
        if value is None:
            return None
        if not isinstance(value, list) or not all(_is_number(v) for v in value):
            raise self.fail(key, f"should be a list of numbers, not {value!r}")
        return list(value)

    def matrix(self, key: str, rows: int, cols: int, required: bool = True) -> Matrix | None:
        """A ``rows x cols`` matrix of numbers (NaN and infinities allowed: finiteness is the user's check)."""
        value = self._get(key, required)
        if value is None:
            return None
        ok = (
            isinstance(value, list)
            and len(value) == rows
            and all(isinstance(r, list) and len(r) == cols and all(_is_number(v) for v in r) for r in value)
        )
        if not ok:
            raise self.fail(key, f"should be a {rows}x{cols} matrix of numbers, not {value!r}")
        return [list(r) for r in value]

    def mapping(self, key: str, required: bool = True) -> dict[str, Any] | None:
        value = self._get(key, required)
        if value is None:
            return None
        if not isinstance(value, Mapping):
            raise self.fail(key, f"should be a mapping, not {value!r}")
        return dict(value)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)
