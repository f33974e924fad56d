"""What the MCAP and the video of ``croptrail predict`` draw: the class palette, the overlay and the confidence map.

One palette for both outputs: classes known by name get a fixed colour (background dark grey, crop green, weed
red, fruit orange, ...), any other class the colour of its index in :data:`FALLBACK`, so the same class list
always gets the same colours. The overlay is the colourised label map blended over the RGB frame
(:data:`ALPHA`); the confidence map (the max softmax, quantised to uint8: 255 = 1.0) is drawn with OpenCV's
viridis colormap. :func:`check_frame` is the one check of what a writer is given; its :class:`OverlayError` says
what is wrong with which frame.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import cv2
import numpy as np
from numpy.typing import NDArray

from data_schema.storage.atomic import atomic_file
from stages.predict.errors import OverlayError

#: Colours (RGB) of the class names croptrail's presets and the published data sets use.
NAMED: dict[str, tuple[int, int, int]] = {
    "background": (40, 40, 40),
    "soil": (40, 40, 40),
    "crop": (40, 200, 60),
    "weed": (230, 40, 40),
    "fruit": (255, 150, 0),
    "leaf": (120, 220, 80),
    "stem": (160, 110, 60),
}
#: Colours (RGB) of other classes, by class index (cycled beyond its length).
FALLBACK: tuple[tuple[int, int, int], ...] = (
    (40, 40, 40),
    (40, 200, 60),
    (230, 40, 40),
    (60, 120, 240),
    (250, 220, 40),
    (200, 60, 220),
    (40, 220, 220),
    (255, 150, 0),
    (150, 150, 150),
    (120, 60, 20),
)
#: Weight of the class colour in the overlay (the RGB frame has 1 - ALPHA).
ALPHA = 0.5


def default_colours(class_names: Sequence[str]) -> NDArray[np.uint8]:
    """``[K, 3]`` uint8 RGB colours of ``class_names``: by name where the name is known, else by index."""
    rows = [NAMED.get(name.lower(), FALLBACK[k % len(FALLBACK)]) for k, name in enumerate(class_names)]
    return np.array(rows, dtype=np.uint8).reshape(len(class_names), 3)


def check_colours(class_names: Sequence[str], colours: Any, where: str) -> NDArray[np.uint8]:
    """The palette to draw with: ``colours`` checked to be uint8 ``[K, 3]`` with a row per class, or the default."""
    if not class_names:
        raise OverlayError(f"{where}: no class names given; pass the model's class list.")
    if colours is None:
        return default_colours(class_names)
    arr = np.asarray(colours)
    if arr.dtype != np.uint8 or arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < len(class_names):
        raise OverlayError(
            f"{where}: colours must be uint8 [K, 3] RGB with a row for each of the {len(class_names)} classes "
            f"{list(class_names)}, got {arr.dtype} {list(arr.shape)}."
        )
    return np.ascontiguousarray(arr[: len(class_names)])


def check_path(path: Any, where: str) -> None:
    """An output file path may not be an existing folder (a typo must not hide a user's directory)."""
    if Path(path).is_dir():
        raise OverlayError(f"{where}: {path} is an existing folder; give the path of a file to write.")


def check_frame(
    rgb: Any, label: Any, confidence: Any, num_classes: int, where: str
) -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]]:
    """``(rgb, label, confidence)`` checked: uint8 ``[H, W, 3]``, ``[h, w]`` and ``[h, w]`` (the label map and its
    confidence at one size, the RGB at any size) and class ids below ``num_classes``."""
    arrays = [np.asarray(rgb), np.asarray(label), np.asarray(confidence)]
    for name, arr, ndim in zip(("rgb", "label", "confidence"), arrays, (3, 2, 2), strict=True):
        if arr.dtype != np.uint8 or arr.ndim != ndim or (ndim == 3 and arr.shape[2] != 3) or 0 in arr.shape:
            want = "[H, W, 3]" if ndim == 3 else "[H, W]"
            raise OverlayError(f"{where}: {name} must be uint8 {want}, got {arr.dtype} {list(arr.shape)}.")
    rgb_a, label_a, conf_a = arrays
    if label_a.shape != conf_a.shape:
        raise OverlayError(
            f"{where}: label {list(label_a.shape)} and confidence {list(conf_a.shape)} must have the same size."
        )
    top = int(label_a.max())
    if top >= num_classes:
        raise OverlayError(
            f"{where}: the label map holds class id {top}, but there are only {num_classes} classes; "
            "pass the model's class list."
        )
    return rgb_a, label_a, conf_a


class _Aborted(Exception):
    """Thrown into the temporary file's context to drop it."""


class FileWriter:
    """Base of the frame-by-frame file writers (MCAP, video): the file is written under a hidden temporary name
    (:func:`data_schema.storage.atomic.atomic_file`); :meth:`close` finishes it and renames it to ``path``, an exception
    inside the ``with`` block (or :meth:`abort`) removes it, and an earlier file at ``path`` is left as it was."""

    def __init__(self, path: str | os.PathLike[str], where: str) -> None:
        check_path(path, where)
        self.path = path
        self.count = 0  # frames added
        self._where = where
        self._stack = ExitStack()
        self._tmp: Path = self._stack.enter_context(atomic_file(path))
        self._done = False

    def _finish(self) -> None:
        """Complete the temporary file (the subclass's encoder flush, summary, ...)."""

    def _discard(self) -> None:
        """Release what writes the temporary file after a failure, quietly."""

    def _check_open(self) -> None:
        if self._done:
            raise OverlayError(f"{self._where}: the writer is closed; add frames before close().")

    def close(self) -> None:
        """Finish the file and move it to ``path``."""
        if self._done:
            return
        try:
            self._finish()
        except BaseException:
            self.abort()
            raise
        self._done = True
        self._stack.close()

    def abort(self) -> None:
        """Drop the temporary file; ``path`` is left as it was."""
        if not self._done:
            self._done = True
            with contextlib.suppress(Exception):  # a half-written file may fail to close; it is removed anyway
                self._discard()
            self._stack.__exit__(_Aborted, _Aborted(), None)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def resize(image: NDArray[np.uint8], width: int, height: int, nearest: bool = False) -> NDArray[np.uint8]:
    """``image`` at ``width x height`` (area-averaged, or nearest for class ids); unchanged when it already is."""
    if image.shape[1] == width and image.shape[0] == height:
        return image
    interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return np.asarray(cv2.resize(image, (width, height), interpolation=interpolation), dtype=np.uint8)


def colourise(label: NDArray[np.uint8], colours: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """RGB ``[h, w, 3]`` of a label map: each class id's palette colour."""
    out: NDArray[np.uint8] = colours[label]
    return out


def overlay(rgb: NDArray[np.uint8], label: NDArray[np.uint8], colours: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The colourised ``label`` blended over ``rgb`` (same size), ``ALPHA`` of the class colour."""
    blended = rgb.astype(np.float32) * (1.0 - ALPHA) + colourise(label, colours).astype(np.float32) * ALPHA
    out: NDArray[np.uint8] = np.clip(blended + 0.5, 0, 255).astype(np.uint8)
    return out


def confidence_rgb(confidence: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """RGB ``[h, w, 3]`` of a quantised confidence map (viridis: dark blue = low, yellow = 1.0)."""
    bgr = cv2.applyColorMap(np.ascontiguousarray(confidence), cv2.COLORMAP_VIRIDIS)
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
