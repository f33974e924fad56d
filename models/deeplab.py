"""DeepLabV3 (Chen et al. 2017, "Rethinking atrous convolution") on a ResNet-50, trained from scratch.

The paper's second still-image baseline (Smitt et al. 2022, §IV-E). torchvision cannot be installed beside
the CPU torch used here (stack-notes.md) and no pretrained weights can be downloaded, so the network is
written out compactly; at width 1.0 it matches torchvision's ``deeplabv3_resnet50`` without the auxiliary
head (~39.6 M parameters). Architecture, with ``w`` the width multiplier:

- **ResNet-50**: stem ``conv7x7/2 (64w) -> BN -> ReLU -> maxpool3x3/2``; four stages of bottleneck blocks
  ``[3, 4, 6, 3]`` with widths ``64w, 128w, 256w, 512w`` (expansion 4, so 256w..2048w out). Stage 2 has
  stride 2. For output stride 16 the last stage replaces its stride by dilation 2; for output stride 8
  stages 3 and 4 use dilation 2 and 4 (the first block of a dilated stage keeps the previous dilation,
  as in torchvision). The last BN of every residual branch starts at zero (Goyal et al. 2017), which
  helps training from scratch.
- **ASPP** (256w channels): a 1x1 branch, three 3x3 atrous branches with rates (6, 12, 18) at output
  stride 16 or (12, 24, 36) at 8, and an image-pooling branch (global average -> 1x1 conv -> ReLU, no BN:
  BN on a 1x1 map fails for batch 1); concat -> 1x1 conv -> BN -> ReLU -> dropout (0.1). torchvision's
  ``deeplabv3_resnet50`` runs at output stride 8, the default here.
- **Rates scaled to small maps** (a deviation, only at CPU sizes): a 3x3 branch whose rate reaches past the
  feature map reads nothing but padding off its centre tap and degenerates into a 1x1 conv. Where the map's
  short side is not larger than the largest rate, :func:`aspp_rates` scales the rates down so the largest is
  one less than that side (64x48 at stride 8: an 8x6 map, rates (2, 3, 5)); at 640x480 (80x60) the standard
  rates hold. The trainer records the rates and the deviation in model.json.
- **Head**: conv3x3 -> BN -> ReLU -> conv1x1 to K logits, bilinear upsampling to the input size.

Fusion level for recurrent wrappers: ``"aspp"``, the ASPP output (256w channels at H/output_stride).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from models.base import LOGITS, Carry, FusionHook, scaled, staged_forward
from models.errors import ModelError

BLOCKS = (3, 4, 6, 3)
ATROUS_RATES = {16: (6, 12, 18), 8: (12, 24, 36)}
#: The stages after the ResNet (:mod:`models.base`).
STAGES = ("aspp", LOGITS)


def aspp_rates(output_stride: int, height: int, width: int) -> tuple[int, ...]:
    """The ASPP rates for a ``width x height`` input: the standard ones of ``output_stride``, or, where the feature
    map's short side is not larger than the largest of them, those scaled so that the largest is one less than it
    (at least 1 each, kept distinct where the map allows)."""
    if output_stride not in ATROUS_RATES:
        raise ModelError(f"DeepLabV3 output_stride must be 8 or 16, got {output_stride}")
    standard = ATROUS_RATES[output_stride]
    side = min(height, width) // output_stride
    if side > max(standard):
        return standard
    reach = max(1, side - 1)
    scaled_rates: list[int] = []
    for rate in standard:
        value = max(1, round(rate * reach / max(standard)))
        if scaled_rates and value <= scaled_rates[-1] and scaled_rates[-1] < reach:
            value = scaled_rates[-1] + 1
        scaled_rates.append(min(value, reach))
    return tuple(scaled_rates)


def conv_bn_relu(in_channels: int, out_channels: int, kernel: int, dilation: int = 1) -> nn.Sequential:
    padding = dilation * (kernel // 2)
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel, padding=padding, dilation=dilation, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


class Bottleneck(nn.Module):
    """ResNet v1.5 bottleneck (stride on the 3x3 conv): 1x1 -> 3x3 (stride, dilation) -> 1x1 (x4), + shortcut."""

    expansion = 4

    def __init__(self, in_channels: int, planes: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        out_channels = planes * self.expansion
        self.conv1 = nn.Conv2d(in_channels, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out_channels, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_channels)
        nn.init.zeros_(self.bn3.weight)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), nn.BatchNorm2d(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = F.relu(self.bn2(self.conv2(y)), inplace=True)
        y = self.bn3(self.conv3(y))
        return F.relu(y + self.shortcut(x), inplace=True)


class ResNet50(nn.Module):
    """The ResNet-50 feature extractor (no pooling, no classifier) at output stride 8 or 16."""

    def __init__(self, width: float = 1.0, output_stride: int = 16, in_channels: int = 3) -> None:
        super().__init__()
        base = scaled(64, width)
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, base, 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(base),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        # stride or dilation of stages 1..4
        dilate = {16: (False, False, False, True), 8: (False, False, True, True)}[output_stride]
        stages, channels, dilation = [], base, 1
        for k, (blocks, dilated) in enumerate(zip(BLOCKS, dilate, strict=True)):
            planes = base * 2**k
            stride = 1 if k == 0 else 2
            previous = dilation
            if dilated:
                dilation, stride = dilation * stride, 1
            layers = [Bottleneck(channels, planes, stride, previous)]
            channels = planes * Bottleneck.expansion
            layers += [Bottleneck(channels, planes, 1, dilation) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*layers))
        self.stages = nn.Sequential(*stages)
        self.out_channels = channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.stages(self.stem(x))  # nn.Module.__call__ is typed Any
        return out


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling with image pooling (DeepLabV3 §3.3)."""

    def __init__(self, in_channels: int, out_channels: int, rates: tuple[int, ...], dropout: float = 0.1) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            [conv_bn_relu(in_channels, out_channels, 1)]
            + [conv_bn_relu(in_channels, out_channels, 3, r) for r in rates]
        )
        self.image_pool = nn.Sequential(
            nn.AdaptiveAvgPool2d(1), nn.Conv2d(in_channels, out_channels, 1), nn.ReLU(inplace=True)
        )
        self.project = nn.Sequential(
            conv_bn_relu(out_channels * (len(rates) + 2), out_channels, 1), nn.Dropout(dropout)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = self.image_pool(x).expand(-1, -1, x.shape[-2], x.shape[-1])
        out: torch.Tensor = self.project(torch.cat([branch(x) for branch in self.branches] + [pooled], dim=1))
        return out


class DeepLabV3(nn.Module):
    """DeepLabV3-ResNet-50 (see the module docstring); fusion level ``"aspp"``."""

    def __init__(
        self,
        num_classes: int,
        width: float = 1.0,
        output_stride: int = 8,
        dropout: float = 0.1,
        in_channels: int = 3,
        atrous_rates: tuple[int, ...] | None = None,
    ) -> None:
        super().__init__()
        if output_stride not in ATROUS_RATES:
            raise ModelError(f"DeepLabV3 output_stride must be 8 or 16, got {output_stride}")
        if num_classes < 1:
            raise ModelError(f"num_classes must be >= 1, got {num_classes}")
        self.num_classes = num_classes
        self.width = width
        self.output_stride = output_stride
        self.backbone = ResNet50(width, output_stride, in_channels)
        channels = scaled(256, width)
        self.atrous_rates = tuple(atrous_rates) if atrous_rates is not None else ATROUS_RATES[output_stride]
        if len(self.atrous_rates) != 3 or min(self.atrous_rates) < 1:
            raise ModelError(f"DeepLabV3 takes three atrous rates >= 1, got {list(self.atrous_rates)}")
        self.aspp = ASPP(self.backbone.out_channels, channels, self.atrous_rates, dropout)
        self.head = nn.Sequential(conv_bn_relu(channels, channels, 3), nn.Conv2d(channels, num_classes, 1))
        self.level_channels = {"aspp": channels}
        self.level_strides = {"aspp": output_stride}

    def check_input_size(self, height: int, width: int) -> None:
        s = self.output_stride
        if height % s or width % s or height <= 0 or width <= 0:
            raise ModelError(
                f"DeepLabV3 at output stride {s} takes images whose sides are multiples of {s}; got {width}x{height}. "
                f"Resize or crop to e.g. {width // s * s}x{height // s * s} (640x480 and 416x704 work)."
            )

    @property
    def stage_names(self) -> tuple[str, ...]:
        """The stages after :meth:`encode` (the ResNet): the ASPP (fusion level ``"aspp"``), then the logits."""
        return STAGES

    def encode(self, x: torch.Tensor) -> Carry:
        self.check_input_size(x.shape[-2], x.shape[-1])
        return (self.backbone(x),)

    def run_stage(self, name: str, carry: Carry) -> Carry:
        if name == "aspp":
            return (self.aspp(carry[0]),)
        if name == LOGITS:  # features at H / output_stride exactly (sides are multiples of it)
            h, w = carry[0].shape[-2:]
            size = (int(h) * self.output_stride, int(w) * self.output_stride)
            return (F.interpolate(self.head(carry[0]), size=size, mode="bilinear", align_corners=False),)
        raise ModelError(f"DeepLabV3 has no stage {name!r}: its stages are {list(STAGES)}")

    def forward(self, x: torch.Tensor, hook: FusionHook | None = None) -> torch.Tensor:
        return staged_forward(self, x, hook)
