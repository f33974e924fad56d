"""UNet baseline of Smitt et al. (2022, §III-C, §IV-E) with the decoder fusion levels F0..F3.

Architecture at width 1.0 (``c = 64``), every block ``conv3x3 -> ReLU -> BN``:

======================  ==========================================  ======================
stage                   layers                                      output
======================  ==========================================  ======================
``enc0..enc3``          2 blocks each, then 2x2 max-pool            c, 2c, 4c, 8c
``bottleneck``          2 blocks (16c), up-conv 3x3 s2 -> 8c        concat enc3: 16c @ H/8
``dec3``                2 blocks (8c), up-conv 3x3 s2 -> 4c         concat enc2: **F3** 8c @ H/4
``dec2``                2 blocks (4c), up-conv -> 2c                concat enc1: **F2** 4c @ H/2
``dec1``                2 blocks (2c), up-conv -> c                 concat enc0: **F1** 2c @ H
``head0``               1 block 2c -> c                             **F0** c @ H
``head``                1 block c -> c, plain conv3x3 c -> K        logits
======================  ==========================================  ======================

The 3x3 transposed up-convolutions make it ~34.5 M parameters at width 1.0, the paper's size. Unlike the
authors' code, the logits are a plain convolution (theirs pass ReLU + BN as well, which stops logits from
going negative). Input sides must be divisible by 16 (four poolings).
"""

from __future__ import annotations

import torch
from torch import nn

from models.base import LOGITS, Carry, FusionHook, scaled, staged_forward
from models.errors import ModelError

#: Fusion levels: name -> (channels in units of the base width c, downsampling factor).
LEVELS: dict[str, tuple[int, int]] = {"F3": (8, 4), "F2": (4, 2), "F1": (2, 1), "F0": (1, 1)}
#: The stages after the encoder, in decoder order (:mod:`models.base`), and the decoder block of F3, F2, F1.
STAGES = ("F3", "F2", "F1", "F0", LOGITS)
_DECODER = {"F3": 0, "F2": 1, "F1": 2}


def conv_block(in_channels: int, out_channels: int) -> list[nn.Module]:
    """``conv3x3 -> ReLU -> BN`` (the order of the paper's code)."""
    return [nn.Conv2d(in_channels, out_channels, 3, padding=1), nn.ReLU(inplace=True), nn.BatchNorm2d(out_channels)]


def double_block(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(*conv_block(in_channels, out_channels), *conv_block(out_channels, out_channels))


def up_conv(in_channels: int, out_channels: int) -> nn.ConvTranspose2d:
    """Exact 2x upsampling by a 3x3 transposed convolution."""
    return nn.ConvTranspose2d(in_channels, out_channels, 3, stride=2, padding=1, output_padding=1)


class UNet(nn.Module):
    """UNet with named decoder fusion levels ``F3, F2, F1, F0`` (see the module docstring)."""

    divisor = 16

    def __init__(self, num_classes: int, width: float = 1.0, in_channels: int = 3) -> None:
        super().__init__()
        if num_classes < 1:
            raise ModelError(f"num_classes must be >= 1, got {num_classes}")
        self.num_classes = num_classes
        self.width = width
        c = scaled(64, width)
        self.level_channels = {name: k * c for name, (k, _) in LEVELS.items()}
        self.level_strides = {name: s for name, (_, s) in LEVELS.items()}

        self.encoder = nn.ModuleList()
        channels = in_channels
        for k in range(4):
            self.encoder.append(double_block(channels, c * 2**k))
            channels = c * 2**k
        self.pool = nn.MaxPool2d(2)
        self.bottleneck = nn.Sequential(double_block(8 * c, 16 * c), up_conv(16 * c, 8 * c))
        # dec3, dec2, dec1: the concat (2 * skip) comes in, 2 blocks, up-conv to the next skip's channels
        self.decoder = nn.ModuleList(
            nn.Sequential(double_block(2 * c * 2**k, c * 2**k), up_conv(c * 2**k, c * 2 ** (k - 1))) for k in (3, 2, 1)
        )
        self.head0 = nn.Sequential(*conv_block(2 * c, c))
        self.head = nn.Sequential(*conv_block(c, c), nn.Conv2d(c, num_classes, 3, padding=1))

    def check_input_size(self, height: int, width: int) -> None:
        if height % self.divisor or width % self.divisor or height <= 0 or width <= 0:
            raise ModelError(
                f"UNet takes images whose sides are multiples of {self.divisor} (4 poolings); got {width}x{height}. "
                f"Resize or crop to e.g. {width // 16 * 16}x{height // 16 * 16} (640x480 and 416x704 work)."
            )

    @property
    def stage_names(self) -> tuple[str, ...]:
        """The decoder stages after :meth:`encode`: the fusion levels in decoder order, then the logits."""
        return STAGES

    def encode(self, x: torch.Tensor) -> Carry:
        """Encoder and bottleneck: ``(bottleneck ⊕ enc3, enc0, enc1, enc2)`` (the skips the decoder still needs)."""
        self.check_input_size(x.shape[-2], x.shape[-1])
        skips = []
        for block in self.encoder:
            x = block(x)
            skips.append(x)
            x = self.pool(x)
        return (torch.cat([self.bottleneck(x), skips[3]], dim=1), skips[0], skips[1], skips[2])

    def run_stage(self, name: str, carry: Carry) -> Carry:
        if name in _DECODER:  # F3, F2, F1: a decoder block, then the concat with the last skip left
            x, *skips = carry
            return (torch.cat([self.decoder[_DECODER[name]](x), skips[-1]], dim=1), *skips[:-1])
        if name == "F0":
            return (self.head0(carry[0]),)
        if name == LOGITS:
            return (self.head(carry[0]),)
        raise ModelError(f"UNet has no stage {name!r}: its stages are {list(STAGES)}")

    def forward(self, x: torch.Tensor, hook: FusionHook | None = None) -> torch.Tensor:
        return staged_forward(self, x, hook)
