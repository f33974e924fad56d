"""Recurrent fusion (Smitt et al. 2022, §III-C) and the one wrapper that makes T-GRU, ST-GRU, T-Atte, ST-Atte.

A :class:`RecurrentSegmenter` wraps a still-image backbone (:mod:`models.base`): at each named fusion level
it combines the current frame's decoder feature with the carried state of that level from the previous
frame, and the result replaces the feature in the decoder and becomes the new state:

- ``gru``: a :class:`ConvGRU` whose hidden state (initially 0) is the carried state (ConvGRU output);
- ``atte``: :class:`SSMA` self-attention fusion of (prior, current); the fused map is the carried state.
  The first frame of a sequence has no prior: it is fused with a prior that is the empty-cell fill value
  (0.1) everywhere, i.e. a registered map into which nothing landed, so that every frame takes the same
  path (the authors' code skips fusion on the first frame instead).

*ST* variants register the carried state into the current frame before fusing it, with
``warp(features [B,C,h,w], shift [B,H,W,2], target_depth [B,H,W]) -> [B,C,h,w]`` (shift in full-resolution
pixels (du, dv), NaN where invalid, target depth 0 where invalid). By default that is
:func:`models.registration.warp`, through one :class:`~models.registration.ShiftField` per frame pair so that
levels of the same size share the resize and z-buffer; any other callable can be injected (``warp=``).
*T* variants carry the state as it is. Nothing else differs between them.

Sequence forward: ``frames [B,N,3,H,W]``, ``shifts [B,N-1,H,W,2]`` and ``target_depths [B,N-1,H,W]``
(pair k registers frame k into frame k+1) -> logits of the last frame ``[B,K,H,W]`` (the labelled one).
It batches what no fusion touches: the backbone's stages before the first fusion level run once on all B*N
frames (so in training their BatchNorm statistics are over B*N frames), the recurrence runs frame by frame, and
the stages after the last fusion level run only for the frames whose logits are returned (see ``forward``).
Streaming: ``reset()``, then ``step(frame, registration)`` per frame, ``registration = (shift, target_depth)``
from the previous frame into this one (``None`` for the first frame, ignored by T variants).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Literal

import torch
from torch import nn

from models.base import SegmentationBackbone
from models.deeplab import DeepLabV3
from models.errors import ModelError
from models.registration import EMPTY_FILL, Rounding, ShiftField, warp_with_index
from models.unet import UNet

Warp = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
Registration = tuple[torch.Tensor, torch.Tensor]
Fusion = Literal["gru", "atte"]
Preset = Literal["field", "glasshouse"]

#: The first frame's attention prior: the empty-cell fill of registered maps (0.1, reference-notes.md).
PRIOR_FILL = EMPTY_FILL
#: SSMA channel compression factor η (paper §IV-E).
ETA = 16

#: Fusion levels per model family and data set (paper §IV-E, reference-notes.md): field = SB20, glasshouse = BUP20.
DEFAULT_LEVELS: dict[tuple[Fusion, Preset], tuple[str, ...]] = {
    ("gru", "glasshouse"): ("F0", "F1"),
    ("gru", "field"): ("F1", "F2"),
    ("atte", "glasshouse"): ("F0", "F1", "F2"),
    ("atte", "field"): ("F1", "F2", "F3"),
}

#: ``build_model`` names -> (fusion, registered); ``None`` for the still-image models.
MODEL_NAMES: dict[str, tuple[Fusion, bool] | None] = {
    "unet": None,
    "deeplabv3": None,
    "t-gru": ("gru", False),
    "st-gru": ("gru", True),
    "t-atte": ("atte", False),
    "st-atte": ("atte", True),
}


class ConvGRU(nn.Module):
    """Convolutional GRU cell (Ballas et al. 2015) with hidden size = input size.

    ``z = σ(W_z * [x, h])``, ``r = σ(W_r * [x, h])``, ``ĥ = tanh(W_h * [x, r ⊙ h])``,
    ``h' = (1 - z) ⊙ h + z ⊙ ĥ``.
    Kernels 3x3, orthogonal initialisation of each gate's kernel, zero biases, ``h0 = 0``.
    """

    def __init__(self, channels: int, kernel_size: int = 3) -> None:
        super().__init__()
        self.channels = channels
        padding = kernel_size // 2
        self.gates = nn.Conv2d(2 * channels, 2 * channels, kernel_size, padding=padding)  # reset, update
        self.candidate = nn.Conv2d(2 * channels, channels, kernel_size, padding=padding)
        with torch.no_grad():
            for chunk in (*self.gates.weight.chunk(2, dim=0), self.candidate.weight):
                nn.init.orthogonal_(chunk)
            for bias in (self.gates.bias, self.candidate.bias):
                if bias is not None:  # Conv2d(bias=True): always, but typed Optional
                    nn.init.zeros_(bias)

    def forward(self, x: torch.Tensor, h: torch.Tensor | None = None) -> torch.Tensor:
        if h is None:
            h = torch.zeros_like(x)
        reset, update = torch.sigmoid(self.gates(torch.cat([x, h], dim=1))).chunk(2, dim=1)
        candidate = torch.tanh(self.candidate(torch.cat([x, reset * h], dim=1)))
        return (1 - update) * h + update * candidate


class SSMA(nn.Module):
    """Self-supervised model adaptation fusion (Valada et al. 2019) of a prior and a current map, both C channels.

    ``cat = [prior, current]`` (2C) -> conv3x3 2C->2C/η + ReLU -> conv3x3 2C/η->2C + gate -> ``W ⊙ cat`` ->
    conv3x3 2C->C + BN. The gate is a sigmoid as the paper says (``gate="tanh"``: the authors' released configs).
    """

    def __init__(self, channels: int, eta: int = ETA, gate: Literal["sigmoid", "tanh"] = "sigmoid") -> None:
        super().__init__()
        if gate not in ("sigmoid", "tanh"):
            raise ModelError(f"SSMA gate must be 'sigmoid' or 'tanh', got {gate!r}")
        self.channels = channels
        cat, mid = 2 * channels, max(1, 2 * channels // eta)
        self.attention = nn.Sequential(
            nn.Conv2d(cat, mid, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, cat, 3, padding=1),
            nn.Sigmoid() if gate == "sigmoid" else nn.Tanh(),
        )
        self.project = nn.Sequential(nn.Conv2d(cat, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels))

    def forward(self, current: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        if prior is None:
            prior = torch.full_like(current, PRIOR_FILL)
        cat = torch.cat([prior, current], dim=1)
        out: torch.Tensor = self.project(self.attention(cat) * cat)  # nn.Module.__call__ is typed Any
        return out


class RecurrentSegmenter(nn.Module):
    """A backbone with recurrent fusion at ``levels``; ``registered=True`` makes it spatial-temporal (ST).

    See the module docstring for the sequence and streaming interfaces.
    """

    def __init__(
        self,
        backbone: SegmentationBackbone,
        levels: Sequence[str],
        fusion: Fusion,
        registered: bool,
        *,
        warp: Warp | None = None,
        rounding: Rounding = "round",
        eta: int = ETA,
        gate: Literal["sigmoid", "tanh"] = "sigmoid",
    ) -> None:
        super().__init__()
        if rounding not in ("round", "trunc"):
            raise ModelError(f"rounding must be 'round' or 'trunc' (the authors'), got {rounding!r}")
        if fusion not in ("gru", "atte"):
            raise ModelError(f"fusion must be 'gru' or 'atte', got {fusion!r}")
        unknown = [level for level in levels if level not in backbone.level_channels]
        if unknown or not levels:
            raise ModelError(
                f"fusion levels {list(levels)} do not fit {type(backbone).__name__}: "
                f"it offers {list(backbone.level_channels)} (name at least one of them)"
            )
        self.backbone = backbone
        self.num_classes = backbone.num_classes
        self.fusion = fusion
        self.registered = registered
        self.levels = tuple(levels)
        self.cells = nn.ModuleDict(
            {
                level: ConvGRU(backbone.level_channels[level])
                if fusion == "gru"
                else SSMA(backbone.level_channels[level], eta, gate)
                for level in self.levels
            }
        )
        #: the injected warp, or None for models.registration's (with ``rounding``)
        self.warp: Warp | None = warp
        self.rounding: Rounding = rounding
        self._state: dict[str, torch.Tensor] | None = None

    # ---------------------------------------------------------------------------------------------- core
    def _frame(
        self, frame: torch.Tensor, state: Mapping[str, torch.Tensor] | None, registration: Registration | None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Logits of one frame and the new state, from the previous frame's state (registered here if ST)."""
        if state is not None and self.registered:
            if registration is None:
                raise ModelError(
                    "a spatial-temporal model needs the registration (shift, target_depth) of the previous frame "
                    "into this one; pass it, or call reset() to start a new sequence"
                )
            shift, target_depth = registration
            self._check_registration(frame, shift, target_depth)
            state = self._register(state, shift, target_depth)
        new_state: dict[str, torch.Tensor] = {}

        def fuse(level: str, feature: torch.Tensor) -> torch.Tensor:
            if level not in self.cells:
                return feature
            fused: torch.Tensor = self.cells[level](feature, None if state is None else state[level])
            new_state[level] = fused
            return fused

        return self.backbone(frame, fuse), new_state

    def _register(
        self, state: Mapping[str, torch.Tensor], shift: torch.Tensor, target_depth: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        if self.warp is not None:
            return {level: self.warp(h, shift, target_depth) for level, h in state.items()}
        field = ShiftField(shift, target_depth, rounding=self.rounding)  # one resize + z-buffer per map size
        return {level: field.warp(h) for level, h in state.items()}

    @staticmethod
    def _check_registration(frame: torch.Tensor, shift: torch.Tensor, target_depth: torch.Tensor) -> None:
        b, _, h, w = frame.shape
        if tuple(shift.shape) != (b, h, w, 2) or tuple(target_depth.shape) != (b, h, w):
            raise ModelError(
                f"registration does not fit frames [B={b}, 3, H={h}, W={w}]: shift {list(shift.shape)} "
                f"(want [B, H, W, 2]), target_depth {list(target_depth.shape)} (want [B, H, W])"
            )

    # ------------------------------------------------------------------------------------------ sequence
    def _check_sequence(
        self, frames: torch.Tensor, shifts: torch.Tensor | None, target_depths: torch.Tensor | None
    ) -> None:
        if frames.ndim != 5:
            raise ModelError(f"frames must be [B, N, 3, H, W], got {list(frames.shape)}")
        b, n = frames.shape[:2]
        if self.registered and n > 1:
            if shifts is None or target_depths is None:
                raise ModelError(
                    "a spatial-temporal model needs shifts [B, N-1, H, W, 2] and target_depths [B, N-1, H, W]"
                )
            if shifts.shape[:2] != (b, n - 1) or target_depths.shape[:2] != (b, n - 1):
                raise ModelError(
                    f"{n} frames need {n - 1} registrations per sample: shifts {list(shifts.shape)}, "
                    f"target_depths {list(target_depths.shape)}"
                )

    def forward(
        self,
        frames: torch.Tensor,
        shifts: torch.Tensor | None = None,
        target_depths: torch.Tensor | None = None,
        return_all: bool = False,
    ) -> torch.Tensor:
        """Logits of the last frame ``[B, K, H, W]`` (all frames ``[B, N, K, H, W]`` with ``return_all``).

        Each piece of work is done once, and batched where no fusion separates the frames: the backbone's
        stages before the first fusion level (encoder, bottleneck, and the decoder levels above it) run once on
        all ``B*N`` frames; from the first to the last fusion level the recurrence runs frame by frame (batch
        ``B``); the stages after the last fusion level and the head run only for the frames whose logits are
        returned (the last one, or all ``N`` as one batch with ``return_all``). In eval mode this equals the
        per-frame forward (:meth:`_forward_per_frame`, what :meth:`step` does) up to float rounding.

        In training mode the BatchNorm layers of the batched stages take their batch statistics over the
        ``B*N`` frames of the batch (the per-frame forward took them over the ``B`` samples of one frame at a
        time, and updated the running statistics ``N`` times per batch); the stages of the recurrence still
        see ``B`` frames at a time.
        """
        self._check_sequence(frames, shifts, target_depths)
        b, n = frames.shape[:2]
        stages = self.backbone.stage_names
        fused = [k for k, name in enumerate(stages) if name in self.cells]
        first, last = fused[0], fused[-1]
        # time-major, so that frame t is the contiguous rows [t*B, (t+1)*B) of every batched tensor
        carry = self.backbone.encode(frames.transpose(0, 1).reshape(n * b, *frames.shape[2:]))
        for name in stages[:first]:
            carry = self.backbone.run_stage(name, carry)
        register = self._sequence_registration(frames, shifts, target_depths)
        state: dict[str, torch.Tensor] | None = None
        kept: list[tuple[torch.Tensor, ...]] = []
        # one split per tensor (its backward is one concat), not N slices (each slice's backward is a full-size add)
        per_frame = list(zip(*(c.chunk(n) for c in carry), strict=True))
        for t in range(n):
            frame_carry = per_frame[t]
            if state is not None and register is not None:
                state = register(t, state)
            new_state: dict[str, torch.Tensor] = {}
            for name in stages[first : last + 1]:
                frame_carry = self.backbone.run_stage(name, frame_carry)
                if name in self.cells:
                    out: torch.Tensor = self.cells[name](frame_carry[0], None if state is None else state[name])
                    new_state[name] = out
                    frame_carry = (out, *frame_carry[1:])
            state = new_state
            if return_all or t == n - 1:
                kept.append(frame_carry)
        tail = tuple(torch.cat(parts, dim=0) for parts in zip(*kept, strict=True)) if return_all else kept[-1]
        for name in stages[last + 1 :]:
            tail = self.backbone.run_stage(name, tail)
        logits = tail[0]
        if return_all:  # [N*B, K, H, W] time-major -> [B, N, K, H, W]
            return logits.view(n, b, *logits.shape[1:]).transpose(0, 1)
        return logits

    def _sequence_registration(
        self, frames: torch.Tensor, shifts: torch.Tensor | None, target_depths: torch.Tensor | None
    ) -> Callable[[int, dict[str, torch.Tensor]], dict[str, torch.Tensor]] | None:
        """``register(t, state)``: the state of frame t-1 registered into frame t (ST models; None for T)."""
        b, n, _, h, w = frames.shape
        if not self.registered or n < 2:
            return None
        assert shifts is not None and target_depths is not None
        self._check_registration(frames[:, 0], shifts[:, 0], target_depths[:, 0])  # every pair has that shape
        warp = self.warp
        if warp is not None:
            return lambda t, state: {
                level: warp(h, shifts[:, t - 1], target_depths[:, t - 1]) for level, h in state.items()
            }
        # one ShiftField for all N-1 pairs (time-major): each map size is resized and z-buffered once, batched
        field = ShiftField(
            shifts.transpose(0, 1).reshape((n - 1) * b, h, w, 2),
            target_depths.transpose(0, 1).reshape((n - 1) * b, h, w),
            rounding=self.rounding,
        )

        def register(t: int, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
            out = {}
            for level, features in state.items():
                winner, hit = field.index((int(features.shape[-2]), int(features.shape[-1])))
                rows = slice((t - 1) * b, t * b)
                out[level] = warp_with_index(features, winner[rows], hit[rows])
            return out

        return register

    def _forward_per_frame(
        self,
        frames: torch.Tensor,
        shifts: torch.Tensor | None = None,
        target_depths: torch.Tensor | None = None,
        return_all: bool = False,
    ) -> torch.Tensor:
        """The reference sequence forward: the whole network frame after frame, as :meth:`step` does.

        What :meth:`forward` was before it batched the work no fusion touches; kept for the equality tests and
        ``benchmarks/bench_train.py`` (it is N times the encoder at batch B, and the head for every frame).
        """
        self._check_sequence(frames, shifts, target_depths)
        n = frames.shape[1]
        state: dict[str, torch.Tensor] | None = None
        outputs = []
        for t in range(n):
            registration = None
            if t > 0 and self.registered:
                assert shifts is not None and target_depths is not None
                registration = (shifts[:, t - 1], target_depths[:, t - 1])
            logits, state = self._frame(frames[:, t], state, registration)
            outputs.append(logits)
        return torch.stack(outputs, dim=1) if return_all else outputs[-1]

    # ----------------------------------------------------------------------------------------- streaming
    def reset(self) -> None:
        """Forget the carried state: the next :meth:`step` starts a new sequence."""
        self._state = None

    @property
    def state(self) -> dict[str, torch.Tensor] | None:
        """The carried state per fusion level (in the last frame's image plane), ``None`` after reset."""
        return self._state

    def step(self, frame: torch.Tensor, registration: Registration | None = None) -> torch.Tensor:
        """Logits ``[B, K, H, W]`` of ``frame [B, 3, H, W]``, carrying the state to the next call.

        ``registration = (shift [B,H,W,2], target_depth [B,H,W])`` of the previous frame into this one; ``None``
        for the first frame after :meth:`reset` (T variants ignore it). The carried state is detached: streaming
        is for inference (run it under ``torch.inference_mode()``); train with the sequence forward.
        """
        if frame.ndim != 4:
            raise ModelError(f"step takes one frame [B, 3, H, W], got {list(frame.shape)}")
        logits, state = self._frame(frame, self._state, registration)
        self._state = {level: h.detach() for level, h in state.items()}
        return logits


def _backbone(
    name: str, num_classes: int, width: float, output_stride: int, atrous_rates: tuple[int, ...] | None
) -> UNet | DeepLabV3:
    if name == "unet":
        return UNet(num_classes, width=width)
    if name == "deeplabv3":
        return DeepLabV3(num_classes, width=width, output_stride=output_stride, atrous_rates=atrous_rates)
    raise ModelError(f"unknown backbone {name!r}: choose 'unet' or 'deeplabv3'")


def build_model(
    name: str,
    num_classes: int,
    preset: Preset = "field",
    width: float = 1.0,
    *,
    levels: Iterable[str] | None = None,
    backbone: str = "unet",
    output_stride: int = 8,
    atrous_rates: tuple[int, ...] | None = None,
    eta: int = ETA,
    gate: Literal["sigmoid", "tanh"] = "sigmoid",
    warp: Warp | None = None,
    rounding: Rounding = "round",
) -> nn.Module:
    """One of ``unet, deeplabv3, t-gru, st-gru, t-atte, st-atte`` for ``num_classes`` classes.

    ``preset`` (``field`` = SB20-like, ``glasshouse`` = BUP20-like) picks the paper's fusion levels unless
    ``levels`` names others. The recurrent models wrap a UNet by default; ``backbone="deeplabv3"`` wraps
    DeepLabV3 instead (its one fusion level is ``"aspp"``). ``width`` scales every channel count.
    ``gate`` is the SSMA gate (the paper's sigmoid; ``"tanh"``: the authors' configs), ``rounding`` the
    warp's destination rule (``"trunc"``: the authors' code), ``warp`` an injected warp replacing both.
    """
    key = name.lower()
    if key not in MODEL_NAMES:
        raise ModelError(f"unknown model {name!r}: choose one of {', '.join(MODEL_NAMES)}")
    if preset not in ("field", "glasshouse"):
        raise ModelError(f"unknown preset {preset!r}: choose 'field' (SB20-like) or 'glasshouse' (BUP20-like)")
    spec = MODEL_NAMES[key]
    if spec is None:
        return _backbone(key, num_classes, width, output_stride, atrous_rates)
    fusion, registered = spec
    base = _backbone(backbone, num_classes, width, output_stride, atrous_rates)
    if levels is None:
        levels = DEFAULT_LEVELS[(fusion, preset)] if backbone == "unet" else ("aspp",)
    return RecurrentSegmenter(
        base,
        tuple(levels),
        fusion,
        registered,
        warp=warp,
        rounding=rounding,
        eta=eta,
        gate=gate,
    )
