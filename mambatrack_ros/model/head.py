"""OSTrack's center head: three conv towers (score, offset, size) on the 16x16 search feature map.

The Hanning window of OSTrack's tracker is a post-process of the tracking runtime, not of the network.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from .presets import ModelConfig


def _conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _tower(cin: int, channels: int, cout: int) -> nn.Sequential:
    """A conv tower: cin -> C -> C/2 -> C/4 -> C/8 (conv-BN-ReLU), then a 1x1 conv to `cout` maps."""
    widths = [cin, channels, channels // 2, channels // 4, channels // 8]
    layers = [_conv_bn_relu(a, b) for a, b in zip(widths, widths[1:])]
    return nn.Sequential(*layers, nn.Conv2d(widths[-1], cout, 1))


class CenterPredictor(nn.Module):
    """Score, offset and size maps from the search features; sizes from the config's ``embed_dim`` (input
    channels), ``head_channels`` and ``feat_size``. With ``box: ban`` the size and offset maps come from
    ``ban.BanBox`` instead, and the head has its score tower only.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        inplanes, channels = config.embed_dim, config.head_channels
        self.feat_size = config.feat_size
        self.ctr = _tower(inplanes, channels, 1)
        if "center" in config.box_parts:
            self.offset = _tower(inplanes, channels, 2)
            self.size = _tower(inplanes, channels, 2)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, feat: Tensor) -> Tensor:
        """The score map of ``feat`` (B, C, S, S): sigmoid, clamped 1e-4."""
        return self.ctr(feat).sigmoid().clamp(1e-4, 1 - 1e-4)

    def box_maps(self, feat: Tensor) -> tuple[Tensor, Tensor]:
        """Size (sigmoid, clamped 1e-4) and offset (raw) maps of ``feat``; not with ``box: ban``."""
        return self.size(feat).sigmoid().clamp(1e-4, 1 - 1e-4), self.offset(feat)

    def cal_bbox(self, score: Tensor, size: Tensor, offset: Tensor) -> Tensor:
        """Box (cx, cy, w, h) normalised to the search crop, at the score map's argmax (OSTrack `cal_bbox`)."""
        idx = score.flatten(1).argmax(dim=1, keepdim=True)
        idx_y = torch.div(idx, self.feat_size, rounding_mode="floor")
        idx_x = idx % self.feat_size
        gather = idx[:, None, :].expand(-1, 2, 1)
        wh = size.flatten(2).gather(2, gather).squeeze(-1)
        off = offset.flatten(2).gather(2, gather).squeeze(-1)
        cx = (idx_x.to(off.dtype) + off[:, :1]) / self.feat_size
        cy = (idx_y.to(off.dtype) + off[:, 1:]) / self.feat_size
        return torch.cat([cx, cy, wh], dim=1)
