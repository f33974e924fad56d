"""The shared shape of the typed readers: a view of one leaf group, and a view of a validated store.

Each store kind (``raw``, ``poses``, ``sequences``, ``registration``) subclasses these with its attrs
model and named arrays, so that opening, naming and group lookup behave the same for every kind.
"""

from __future__ import annotations

import os
from typing import ClassVar, Generic, Self, TypeVar

import zarr

from data_schema.store import Store, ZArray, array_at, open_store


class GroupView:
    """One leaf group of a validated store: its name, the zarr group and ``where`` (path/name, for errors)."""

    def __init__(self, name: str, group: zarr.Group, where: str):
        self.name = name
        self.group = group
        self.where = where

    def has(self, path: str) -> bool:
        """Whether the (optional) array ``path`` was written."""
        return path in self.group

    def array(self, path: str) -> ZArray:
        """The array ``path`` (lazy: slicing reads only the chunks asked for)."""
        return array_at(self.group, path)

    def optional(self, path: str) -> ZArray | None:
        return self.array(path) if self.has(path) else None


G = TypeVar("G", bound=GroupView)


class StoreView(Generic[G]):
    """A validated store of one kind with typed group views, made once per group name."""

    KIND: ClassVar[str]
    VIEW: ClassVar[type[GroupView]]

    def __init__(self, store: Store):
        self.store = store
        self._views: dict[str, G] = {}

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> Self:
        """Open and validate (once per process and unchanged store, see :func:`data_schema.store.open_store`)."""
        return cls(open_store(path, cls.KIND))

    @property
    def path(self) -> str:
        return self.store.path

    @property
    def names(self) -> list[str]:
        """The leaf group names, in stored (sorted) order."""
        return list(self.store.groups)

    def __contains__(self, name: object) -> bool:
        return name in self.store.groups

    def view(self, name: str) -> G:
        """The group ``name``; a StoreError lists the groups there are when it is not in the store."""
        if name not in self._views:
            view = self.VIEW(name, self.store.group(name), f"{self.path}/{name}")
            self._views[name] = view  # type: ignore[assignment]  # VIEW is the G of the subclass
        return self._views[name]
