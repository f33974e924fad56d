"""Streaming inference: one frame in, one label map out, the model's state carried from frame to frame.

The network is fed each frame the way training fed it: the RGB image as :class:`data_schema.dataset.SequenceDataset`
makes it (uint8 / 255, area-resized to the network input, :func:`network_image`) and, for ST models, the
registration Δ of the previous frame into this one (:class:`DeltaSource`). Δ is computed on the fly by the code
``croptrail register`` uses (:func:`models.registration.relative_camera_motion`, paper Eq. 1, and
:func:`~models.registration.compute_shift` at the camera resolution, one pair per call as register does on the
CPU), rounded to the registration store's encoding (int16 fixed point shifts, uint16 millimetre depths: the values
training read back, :func:`as_cached`), and resized to the network input by :class:`models.trained.ToNetworkSize`,
as the training dataset's transform does.

Still-image models run per frame through :func:`models.trained.forward`; recurrent ones through
``RecurrentSegmenter.step`` after ``reset()`` at the start of each recording.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from data_schema.camera import Camera
from data_schema.dataset import RgbResize, resize_rgb
from data_schema.predictions import encode_confidence
from data_schema.raw import RawRecording
from data_schema.registration import shift_scale
from data_schema.store import read
from models.recurrent import RecurrentSegmenter
from models.registration import compute_shift, relative_camera_motion
from models.trained import ToNetworkSize, forward, is_registered, is_still

#: Frames read from the raw store per slice (per-frame reads of sharded arrays cost ~2.4 ms each at 640x480).
READ_BLOCK = 16

Registration = tuple[torch.Tensor, torch.Tensor]
#: ``sink(frame, label [h, w] uint8, confidence [h, w] uint8, rgb [H, W, 3] uint8)``, called once per frame in order.
Sink = Callable[[int, NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]], None]


def network_image(rgb: NDArray[np.uint8], size: Sequence[int], rgb_resize: RgbResize = "area") -> torch.Tensor:
    """``rgb [N, H, W, 3]`` uint8 -> ``[N, 3, h, w]`` float32 in [0, 1] at ``size = (w, h)``, exactly as
    ``SequenceDataset`` makes a sample's frames (``/ 255``, then ``resize_rgb`` (area, or the model's bicubic) if
    the size differs)."""
    width, height = int(size[0]), int(size[1])
    images = torch.from_numpy(np.ascontiguousarray(rgb.transpose(0, 3, 1, 2))).float().div_(255.0)
    if (rgb.shape[2], rgb.shape[1]) != (width, height):
        images = resize_rgb(images, (width, height), rgb_resize)
    return images


def as_cached(shift: torch.Tensor, target_depth: torch.Tensor, scale: float) -> Registration:
    """Δ and z_j as the registration store keeps them and the training dataset reads them back: shifts rounded to the
    int16 fixed point of step ``scale`` (half to even; NaN stays invalid) and depths to whole millimetres (a known
    depth never rounds to 0 = unknown), then decoded to float32 as ``data_schema.registration`` does."""
    stored = torch.round(shift * (1.0 / scale))  # NaN (invalid) stays NaN
    decoded_shift = stored * scale  # a power of two: exact, as decode_shift
    mm = torch.maximum(torch.round(target_depth * 1000.0), (target_depth > 0).to(target_depth.dtype)).clamp_(max=65535)
    decoded_depth = mm * 0.001  # float32 x float32(0.001), as decode_depth
    return decoded_shift, decoded_depth


class DeltaSource:
    """The registration Δ of frame ``i`` into frame ``j`` of one recording, at the network input ``size``.

    ``trajectory`` is the recording's ``[frame, 4, 4]`` T_odom_base of the chosen pose source, or ``None`` for
    identity Δ (``--odometry none``: the camera taken as not moving). A pair whose pose is not finite gets an
    all-invalid Δ from ``compute_shift`` (the carried state is then replaced by the empty fill): :attr:`invalid`.
    """

    def __init__(
        self, camera: Camera, trajectory: NDArray[np.float64] | None, size: Sequence[int], device: torch.device
    ):
        self.device = device
        self.K = torch.tensor(camera.K, dtype=torch.float64, device=device)
        self.E = torch.tensor(camera.T_base_camera, dtype=torch.float64)
        self.trajectory = None if trajectory is None else torch.from_numpy(np.asarray(trajectory, dtype=np.float64))
        self.scale = shift_scale(camera.width, camera.height)
        self.resize = ToNetworkSize(size)
        self.invalid = 0

    def motion(self, i: int, j: int) -> torch.Tensor:
        """``T_cj_ci [1, 4, 4]`` float64 (paper Eq. 1), the identity without a trajectory."""
        if self.trajectory is None:
            return torch.eye(4, dtype=torch.float64)[None]
        return relative_camera_motion(self.E, self.trajectory[i : i + 1], self.trajectory[j : j + 1])

    def __call__(self, depth_mm: NDArray[np.uint16], i: int, j: int) -> Registration:
        """Δ of frame ``i`` (depth ``depth_mm [H, W]``) into frame ``j``: ``(shift [1, h, w, 2], depth [1, h, w])``."""
        T = self.motion(i, j)
        if not bool(torch.isfinite(T).all()):
            self.invalid += 1
        depth = torch.from_numpy(depth_mm.astype(np.float32) * np.float32(0.001))[None].to(self.device)
        shift, target_depth = compute_shift(depth, T.to(self.device), self.K)
        shift, target_depth = as_cached(shift, target_depth, self.scale)
        item = self.resize({"shift": shift, "target_depth": target_depth})
        return item["shift"], item["target_depth"]


@dataclass
class StreamStats:
    frames: int
    seconds: float
    #: time spent computing Δ (its depth read with the frames), a part of ``seconds``
    registration_seconds: float
    #: frame pairs whose Δ had no usable pose
    invalid_pairs: int


def predict_frame(
    network: nn.Module, model_name: str, image: torch.Tensor, registration: Registration | None
) -> torch.Tensor:
    """Logits ``[1, K, h, w]`` of one frame ``[1, 3, h, w]``, carrying a recurrent model's state to the next call."""
    if is_still(model_name):
        return forward(network, model_name, image[:, None])
    if not isinstance(network, RecurrentSegmenter):
        raise TypeError(f"{model_name} should be a RecurrentSegmenter, got {type(network).__name__}")  # a croptrail bug
    logits: torch.Tensor = network.step(image, registration if is_registered(model_name) else None)
    return logits


def stream_recording(
    network: nn.Module,
    model_name: str,
    recording: RawRecording,
    delta: DeltaSource | None,
    size: Sequence[int],
    device: torch.device,
    sink: Sink,
    advance: Callable[[], Any] | None = None,
    rgb_resize: RgbResize = "area",
) -> StreamStats:
    """Every frame of ``recording`` in stored (time) order through the network, the state carried from one to the next
    (reset at the start); each frame's label map (argmax of the logits, as evaluate) and confidence (max softmax,
    quantised) go to ``sink``. ``delta`` is needed by ST models (``None`` otherwise)."""
    started = time.perf_counter()
    registration_seconds = 0.0
    if isinstance(network, RecurrentSegmenter):
        network.reset()
    registered = is_registered(model_name)
    if registered and delta is None:
        raise ValueError(f"{model_name} needs a DeltaSource")  # a croptrail bug: run() checks the pose source first
    n = recording.frames
    previous_depth: NDArray[np.uint16] | None = None
    with torch.inference_mode():
        for lo in range(0, n, READ_BLOCK):
            hi = min(n, lo + READ_BLOCK)
            rgb = read(recording.rgb, slice(lo, hi))
            depth = read(recording.depth, slice(lo, hi)) if registered else None
            images = network_image(rgb, size, rgb_resize).to(device)
            for k in range(hi - lo):
                t = lo + k
                registration = None
                if registered and t > 0:
                    assert delta is not None and previous_depth is not None
                    tick = time.perf_counter()
                    registration = delta(previous_depth, t - 1, t)
                    registration_seconds += time.perf_counter() - tick
                logits = predict_frame(network, model_name, images[k : k + 1], registration)
                label = logits.argmax(1)[0].to(torch.uint8).cpu().numpy()
                confidence = encode_confidence(torch.softmax(logits, 1).amax(1)[0].cpu().numpy())
                sink(t, label, confidence, rgb[k])
                if depth is not None:
                    previous_depth = depth[k]
                if advance is not None:
                    advance()
    return StreamStats(
        frames=n,
        seconds=time.perf_counter() - started,
        registration_seconds=registration_seconds,
        invalid_pairs=0 if delta is None else delta.invalid,
    )
