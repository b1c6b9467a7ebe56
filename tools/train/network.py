"""DRBox-v2 networks: the paper's VGG16 (conv3_3 + conv4_3, FPN-fused) and the compact backbone we ship.

Both end in the same heads: for every prior (feature map, row-major y, x, then size, then angle — the order of
:func:`daemon.detect.priors.make_priors`) five box offsets and ``num_classes + 1`` class logits (0 =
background). Prior decoding and NMS are not part of the network: they run in NumPy at inference.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

BACKBONES = ("compact", "vgg16")
INPUT_MEAN, INPUT_STD = 127.5, 64.0
HEIGHT_MEAN_MM, HEIGHT_STD_MM = 50.0, 50.0
"""Normalisation of the optional fourth input channel, height above the board (:mod:`daemon.height_map`)."""


def conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    """Convolution + batch norm + ReLU (ReLU fuses into int8 convolutions; SiLU would not)."""
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class CompactBackbone(nn.Module):
    """~0.7 GFLOP at 300×300: plain 3×3 stages to stride 16, top-down fusion to stride 8 and 4."""

    def __init__(self, width: int = 32, in_channels: int = 3) -> None:
        super().__init__()
        w = width
        self.stem = conv_bn(in_channels, w // 2, stride=2)                                  # 150
        self.s4 = nn.Sequential(conv_bn(w // 2, w, stride=2), conv_bn(w, w))        # 75
        self.s8 = nn.Sequential(conv_bn(w, 2 * w, stride=2), conv_bn(2 * w, 2 * w))  # 38
        self.s16 = nn.Sequential(conv_bn(2 * w, 3 * w, stride=2), conv_bn(3 * w, 3 * w), conv_bn(3 * w, 3 * w))  # 19
        self.top16 = conv_bn(3 * w, 2 * w, k=1)
        self.fuse8 = conv_bn(2 * w, 2 * w)
        self.top8 = conv_bn(2 * w, w, k=1)
        self.fuse4 = conv_bn(w, w)
        self.channels = (w, 2 * w)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c4 = self.s4(self.stem(x))
        c8 = self.s8(c4)
        c16 = self.s16(c8)
        p8 = self.fuse8(c8 + F.interpolate(self.top16(c16), size=c8.shape[-2:], mode="nearest"))
        p4 = self.fuse4(c4 + F.interpolate(self.top8(p8), size=c4.shape[-2:], mode="nearest"))
        return p4, p8


class VGG16Backbone(nn.Module):
    """The paper's backbone: VGG16 to conv4_3; conv3_3 (stride 4) fused with upsampled conv4_3 (stride 8)."""

    def __init__(self, in_channels: int = 3) -> None:
        super().__init__()

        def block(cin: int, cout: int, n: int) -> list[nn.Module]:
            layers: list[nn.Module] = []
            for i in range(n):
                layers += [nn.Conv2d(cin if i == 0 else cout, cout, 3, padding=1), nn.ReLU(inplace=True)]
            return layers

        pool = nn.MaxPool2d(2, 2, ceil_mode=True)
        self.to_conv3_3 = nn.Sequential(*block(in_channels, 64, 2), pool, *block(64, 128, 2), pool, *block(128, 256, 3))
        self.to_conv4_3 = nn.Sequential(nn.MaxPool2d(2, 2, ceil_mode=True), *block(256, 512, 3))
        self.lateral = nn.Conv2d(512, 256, 1)
        self.fuse = conv_bn(256, 256)
        self.channels = (256, 512)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c3 = self.to_conv3_3(x)
        c4 = self.to_conv4_3(c3)
        p3 = self.fuse(c3 + F.interpolate(self.lateral(c4), size=c3.shape[-2:], mode="nearest"))
        return p3, c4


class DRBoxNet(nn.Module):
    """Backbone + per-level heads; ``forward`` returns (offsets (B, P, 5), class logits (B, P, C + 1)).

    ``in_channels`` is 3 (BGR) or 4 (BGR + height above the board, mm).
    """

    def __init__(self, anchors_per_level: Sequence[int], num_classes: int = 1, backbone: str = "compact",
                 width: int = 32, in_channels: int = 3) -> None:
        super().__init__()
        if backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {backbone!r} (choose from {', '.join(BACKBONES)})")
        if len(anchors_per_level) != 2:
            raise ValueError("the DRBox-v2 heads sit on two feature maps (strides 4 and 8)")
        if in_channels not in (3, 4):
            raise ValueError(f"in_channels must be 3 (BGR) or 4 (BGR + height), got {in_channels}")
        self.in_channels = in_channels
        self.backbone = (CompactBackbone(width, in_channels) if backbone == "compact"
                         else VGG16Backbone(in_channels))
        mean = [INPUT_MEAN] * 3 + [HEIGHT_MEAN_MM] * (in_channels - 3)
        std = [INPUT_STD] * 3 + [HEIGHT_STD_MM] * (in_channels - 3)
        # not in the state dict, so checkpoints of either kind load as before
        self.register_buffer("mean", torch.tensor(mean).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, -1, 1, 1), persistent=False)
        self.num_classes = num_classes
        self.anchors = tuple(anchors_per_level)
        self.loc = nn.ModuleList(nn.Conv2d(c, a * 5, 3 if backbone == "vgg16" else 1, padding="same")
                                 for c, a in zip(self.backbone.channels, self.anchors, strict=True))
        self.cls = nn.ModuleList(nn.Conv2d(c, a * (num_classes + 1), 3 if backbone == "vgg16" else 1, padding="same")
                                 for c, a in zip(self.backbone.channels, self.anchors, strict=True))
        for head in self.cls:  # start with every prior confidently background (focal-loss practice)
            nn.init.constant_(head.bias, 0.0)
            with torch.no_grad():
                head.bias.view(-1, num_classes + 1)[:, 0] = 4.0

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x``: BGR images (B, 3, S, S) with values 0..255, plus the height in mm as a fourth channel if the
        model takes it; normalised here so the ONNX graph takes raw pixels and millimetres."""
        feats = self.backbone((x - self.mean) / self.std)
        b = x.shape[0]
        locs = [h(f).permute(0, 2, 3, 1).reshape(b, -1, 5) for h, f in zip(self.loc, feats, strict=True)]
        confs = [h(f).permute(0, 2, 3, 1).reshape(b, -1, self.num_classes + 1)
                 for h, f in zip(self.cls, feats, strict=True)]
        return torch.cat(locs, dim=1), torch.cat(confs, dim=1)


def count_macs(model: DRBoxNet, size: int = 300) -> int:
    """Multiply-accumulates of one forward pass at ``size``×``size`` (convolutions only: they are >99 %)."""
    total = 0

    def hook(m: nn.Conv2d, _inp: tuple[torch.Tensor], out: torch.Tensor) -> None:
        nonlocal total
        total += out.numel() * (m.in_channels // m.groups) * m.kernel_size[0] * m.kernel_size[1]

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    was_training = model.training
    model.eval()
    with torch.no_grad():
        model(torch.zeros(1, model.in_channels, size, size))
    model.train(was_training)
    for h in handles:
        h.remove()
    return total
