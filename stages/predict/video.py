"""The ``--video`` output of ``croptrail predict``: an H.264 video of RGB | prediction | confidence, side by side.

Each frame is three panels at the size of the first RGB frame added (the camera's, normally): the RGB frame, the
colourised prediction blended over it (:func:`stages.predict.overlay.overlay`, the palette the MCAP uses, with a
legend of the class colours) and the confidence map (viridis, dark blue = low, yellow = 1.0). Label and
confidence maps of another size (the network's) are resized to the panel with nearest-neighbour sampling, so
every class id stays a class id; later frames of another size are resized to the first one's.

Encoder: PyAV's libx264 (the ``av`` wheels bundle FFmpeg with libx264), yuv420p, CRF 20. OpenCV is not used: its
pip wheel (opencv-python-headless 5.1) has no software H.264 encoder: ``VideoWriter`` with ``avc1``/``H264``
only tries ``h264_v4l2m2m``, a hardware encoder that is absent here, and fails to open (checked on this machine;
only ``mp4v``, MPEG-4 Part 2, works there). yuv420p needs even sizes: an odd frame is padded by one edge pixel.

The container follows the suffix (``.mp4``/``.m4v``: MP4, ``.mov``: QuickTime, ``.mkv``: Matroska). The file is
written under a hidden temporary name and renamed when :meth:`OverlayVideoWriter.close` finishes it; when the
``with`` block raises, the temporary is removed and an earlier file at ``path`` is left as it was.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
from numpy.typing import NDArray

from stages.predict.overlay import (
    FileWriter,
    OverlayError,
    check_colours,
    check_frame,
    confidence_rgb,
    overlay,
    resize,
)

CONTAINERS = {".mp4": "mp4", ".m4v": "mp4", ".mov": "mov", ".mkv": "matroska"}
CODEC = "libx264"
CRF = 20
#: Panels narrower than this get no caption and no legend (the text would cover them).
MIN_CAPTION_WIDTH = 160


class OverlayVideoWriter(FileWriter):
    """Writes one H.264 video, frame by frame: ``with OverlayVideoWriter(path, fps, names) as v: v.add(rgb, ...)``.

    ``fps`` is the frame rate of the video (the recording's, e.g. 15); ``class_names`` the model's class list;
    ``colours`` an optional uint8 ``[K, 3]`` RGB palette (default: :func:`stages.predict.overlay.default_colours`).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        fps: float,
        class_names: Sequence[str],
        colours: NDArray[np.uint8] | None = None,
    ) -> None:
        where = f"video output {path}"
        suffix = Path(path).suffix.lower()
        if suffix not in CONTAINERS:
            raise OverlayError(f"{where}: unknown video suffix {suffix!r}; name the file {', '.join(CONTAINERS)}.")
        if not np.isfinite(fps) or not 0 < fps <= 1000:
            raise OverlayError(f"{where}: fps must be a frame rate in (0, 1000], got {fps!r}.")
        self.fps = float(fps)
        self.class_names = list(class_names)
        self.colours = check_colours(self.class_names, colours, where)
        self.panel_size: tuple[int, int] | None = None  # (width, height), from the first frame
        self._stream: Any = None
        super().__init__(path, where)
        try:
            self._container: Any = av.open(str(self._tmp), mode="w", format=CONTAINERS[suffix])
        except BaseException:
            self.abort()
            raise

    def _open_stream(self, width: int, height: int) -> None:
        stream = self._container.add_stream(CODEC, rate=Fraction(self.fps).limit_denominator(1001))
        stream.width, stream.height = width, height
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": str(CRF), "preset": "veryfast"}
        self._stream = stream

    def compose(self, rgb: NDArray[np.uint8], label: NDArray[np.uint8], confidence: NDArray[np.uint8]) -> NDArray[Any]:
        """The video frame ``[H, 3 W, 3]`` RGB of one prediction (checked inputs; sets the panel size on first use)."""
        if self.panel_size is None:
            self.panel_size = (rgb.shape[1], rgb.shape[0])
        width, height = self.panel_size
        rgb = resize(rgb, width, height)
        label = resize(label, width, height, nearest=True)
        confidence = resize(confidence, width, height, nearest=True)
        panels = [rgb.copy(), overlay(rgb, label, self.colours), confidence_rgb(confidence)]
        if width >= MIN_CAPTION_WIDTH:
            self._annotate(panels)
        frame = np.concatenate(panels, axis=1)
        pad_y, pad_x = frame.shape[0] % 2, frame.shape[1] % 2
        if pad_y or pad_x:
            frame = np.pad(frame, ((0, pad_y), (0, pad_x), (0, 0)), mode="edge")
        return frame

    def _annotate(self, panels: list[NDArray[np.uint8]]) -> None:
        """Captions; on the prediction panel a legend of colour swatches on a dark box (a class colour is never
        text on a background of its own colour); on the confidence panel a viridis scale bar from 0 to 1."""
        height, width = panels[0].shape[:2]
        scale = max(0.45, height / 640)
        thick = max(1, round(scale * 2))
        line = round(28 * scale) + 6

        def text(img: NDArray[np.uint8], s: str, x: int, y: int) -> None:
            cv2.putText(img, s, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
            cv2.putText(img, s, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick, cv2.LINE_AA)

        for img, caption in zip(panels, ("RGB", "prediction", "confidence (max softmax)"), strict=True):
            text(img, caption, 8, line)
        self._legend(panels[1], line, text)
        self._scale_bar(panels[2], line, text)

    def _legend(self, img: NDArray[np.uint8], line: int, text: Any) -> None:
        swatch = line - 8
        rows = len(self.class_names)
        box_w = min(img.shape[1] - 8, 16 + swatch + max(len(n) for n in self.class_names) * swatch * 3 // 4 + 40)
        top = line + 6
        bottom = min(img.shape[0] - 2, top + rows * line + 4)
        region = img[top:bottom, 4 : 4 + box_w]
        region[:] = (region.astype(np.uint16) * 2 // 7).astype(np.uint8)  # darkened: white text and swatches read
        for k, name in enumerate(self.class_names):
            y0 = top + 4 + k * line
            if y0 + swatch > bottom:
                break
            colour = tuple(int(c) for c in self.colours[k])
            cv2.rectangle(img, (10, y0), (10 + swatch, y0 + swatch), colour, thickness=-1)
            cv2.rectangle(img, (10, y0), (10 + swatch, y0 + swatch), (255, 255, 255), thickness=1)
            text(img, f"{k} {name}", 18 + swatch, y0 + swatch - 2)

    def _scale_bar(self, img: NDArray[np.uint8], line: int, text: Any) -> None:
        height, width = img.shape[:2]
        bar_w = max(8, width // 32)
        top, bottom = line + 10, max(line + 20, height - line)
        x1 = width - 8
        x0 = x1 - bar_w
        values = np.linspace(255, 0, bottom - top).round().astype(np.uint8)  # 1.0 at the top
        img[top:bottom, x0:x1] = confidence_rgb(np.repeat(values[:, None], bar_w, axis=1))
        cv2.rectangle(img, (x0 - 1, top - 1), (x1, bottom), (255, 255, 255), thickness=1)
        label_w = cv2.getTextSize("1.0", cv2.FONT_HERSHEY_SIMPLEX, line / 34, 1)[0][0]
        text(img, "1.0", x0 - label_w - 10, top + line // 2)
        text(img, "0", x0 - label_w - 10, bottom)

    def add(self, rgb: NDArray[np.uint8], label: NDArray[np.uint8], confidence: NDArray[np.uint8]) -> None:
        """One frame: RGB ``[H, W, 3]`` (any size), label and confidence ``[h, w]`` uint8."""
        self._check_open()
        rgb, label, confidence = check_frame(
            rgb, label, confidence, len(self.class_names), f"{self._where}, frame {self.count}"
        )
        frame = self.compose(rgb, label, confidence)
        if self._stream is None:
            self._open_stream(frame.shape[1], frame.shape[0])
        video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        video_frame.pts = self.count
        for packet in self._stream.encode(video_frame):
            self._container.mux(packet)
        self.count += 1

    def _finish(self) -> None:
        """Flush the encoder and finish the container. A video needs a frame."""
        if self._stream is None:
            raise OverlayError(f"{self._where}: no frame was added; a video needs at least one.")
        for packet in self._stream.encode(None):
            self._container.mux(packet)
        self._container.close()

    def _discard(self) -> None:
        if hasattr(self, "_container"):
            self._container.close()
