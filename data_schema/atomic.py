"""All-or-nothing outputs: the one way croptrail replaces a store, a folder of bags, a report or a file.

Every output is built under a temporary sibling (``.<name>.tmp-<random>``, same folder, so the final
rename stays on one file system) and moved over its destination only when the writer finished
without an error. A killed or failed run therefore leaves the previous output intact and at most a
hidden ``.tmp-`` folder behind (a failure that Python sees removes it too). Single files (a metrics
JSON, a model's ``model.json``) are written beside themselves and renamed over, by :func:`atomic_write_text`
(text) or :func:`atomic_file` (a file another library writes: an MCAP, a video).
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_directory(dest: str | os.PathLike[str], *, refuse: Callable[[Path], None] | None = None) -> Iterator[Path]:
    """Yield an empty temporary sibling of ``dest`` to write into; on success it replaces ``dest``.

    ``refuse`` is called with ``dest`` before anything is created: it raises the caller's own error
    when ``dest`` must not be replaced (a path that is not an earlier output of the same kind), so a
    typo cannot delete a user's folder. When the block raises, the temporary is removed and ``dest``
    is left as it was. The parent folder is created when missing.
    """
    path = Path(dest)
    if refuse is not None:
        refuse(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        yield tmp
        replace_directory(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def replace_directory(tmp: Path, dest: Path) -> None:
    """Move a finished directory over ``dest``: the old one is renamed aside first and deleted last, so
    at every instant ``dest`` is either the complete old output or the complete new one."""
    old = dest.with_name(f".{dest.name}.old-{uuid.uuid4().hex[:8]}")
    if dest.exists():
        os.replace(dest, old)
    os.replace(tmp, dest)
    shutil.rmtree(old, ignore_errors=True)


@contextmanager
def atomic_file(dest: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a hidden temporary sibling path of ``dest`` (``.<name>.tmp-<random>``, not yet created) to write one
    file into (a binary file written by another library: an MCAP, a video); on success it is renamed over ``dest``.
    When the block raises, the temporary is removed and ``dest`` is left as it was. The parent folder is created
    when missing."""
    path = Path(dest)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write one file all or nothing: to a hidden ``.<name>.tmp`` beside it, then renamed over it."""
    dest = Path(path)
    tmp = dest.with_name(f".{dest.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, dest)
