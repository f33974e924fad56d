"""What every segmentation backbone of croptrail offers, so that one recurrent wrapper fits them all.

A backbone is an ``nn.Module`` mapping RGB ``[B, 3, H, W]`` in ``[0, 1]`` to logits ``[B, K, H, W]``. It
names the decoder features where a recurrent wrapper may fuse temporal information (its *fusion levels*,
``level_channels``: name -> channels) and, during ``forward(x, hook)``, passes each of them, in decoder
order, through ``hook(name, feature) -> feature``: whatever the hook returns replaces the feature. The
still-image model is ``forward(x)`` (no hook). ``level_strides`` gives each level's downsampling factor.

The same forward, in pieces (what lets a recurrent wrapper batch the work no fusion touches over all frames of
a sequence): ``encode(x) -> carry`` runs everything before the first stage, then ``run_stage(name, carry)``
for each name of ``stage_names`` in order; every fusion level is one stage (its output feature is ``carry[0]``)
and the last stage, ``"logits"``, leaves the logits in ``carry[0]``. A *carry* is a tuple of tensors whose first
dimension is the batch (the current feature first, then what later stages still need, e.g. UNet skips), so it
can be split and joined along the batch. :func:`staged_forward` is ``forward(x, hook)`` from the pieces.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import torch
from torch import nn

#: ``hook(level_name, feature [B, C, h, w]) -> feature [B, C, h, w]``, called once per fusion level.
FusionHook = Callable[[str, torch.Tensor], torch.Tensor]
#: The running state of a staged forward: the current feature first, then what later stages need; batch first.
Carry = tuple[torch.Tensor, ...]
#: The name of the last stage of every backbone (its ``carry[0]`` is the logits).
LOGITS = "logits"


@runtime_checkable
class SegmentationBackbone(Protocol):
    # Read-only members (properties): a plain annotation would make them settable, which mypy checks
    # invariantly, so a backbone's dict[str, int] would not satisfy Mapping[str, int].
    @property
    def num_classes(self) -> int: ...

    @property
    def level_channels(self) -> Mapping[str, int]: ...

    @property
    def level_strides(self) -> Mapping[str, int]: ...

    # nn.Module types __call__ as an attribute ``Callable[..., Any]``; the typed signature is forward's.
    def __call__(self, *args: Any, **kwargs: Any) -> Any: ...

    def forward(self, x: torch.Tensor, hook: FusionHook | None = None) -> torch.Tensor: ...

    def check_input_size(self, height: int, width: int) -> None: ...

    @property
    def stage_names(self) -> tuple[str, ...]: ...

    def encode(self, x: torch.Tensor) -> Carry: ...

    def run_stage(self, name: str, carry: Carry) -> Carry: ...


class Staged(Protocol):
    """What :func:`staged_forward` needs of a backbone."""

    @property
    def stage_names(self) -> tuple[str, ...]: ...

    @property
    def level_channels(self) -> Mapping[str, int]: ...

    def encode(self, x: torch.Tensor) -> Carry: ...

    def run_stage(self, name: str, carry: Carry) -> Carry: ...


def staged_forward(backbone: Staged, x: torch.Tensor, hook: FusionHook | None = None) -> torch.Tensor:
    """``backbone.forward(x, hook)`` from its pieces: encode, then every stage, the hook after each fusion level."""
    carry = backbone.encode(x)
    for name in backbone.stage_names:
        carry = backbone.run_stage(name, carry)
        if hook is not None and name in backbone.level_channels:
            carry = (hook(name, carry[0]), *carry[1:])
    return carry[0]


def scaled(channels: int, width: float) -> int:
    """``channels`` at width multiplier ``width`` (at least 1)."""
    if width <= 0:
        raise ValueError(f"width multiplier must be > 0, got {width}")
    return max(1, int(round(channels * width)))


def count_parameters(module: nn.Module) -> int:
    """Number of parameters (works on meta-device modules too)."""
    return sum(p.numel() for p in module.parameters())
