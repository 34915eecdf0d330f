"""OSTrack's center head: three conv towers (score, offset, size) on the 16x16 search feature map.

The Hanning window of OSTrack's tracker is a post-process of the tracking runtime, not of the network.
With ``size_prior: template`` the size tower predicts the log change from a reference box (the template's
shape at the search crop's scale) instead of the size itself: trained on a few real sequences, an absolute
size head returns the shapes of their targets for any target, while the reference carries the shape of this
one.
"""
from __future__ import annotations

from typing import Optional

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


LOG_SIZE_RANGE = 3.0
"""The size tower's log change from the reference is clamped to +-this (a factor of 20)."""


def size_reference(aspect: Tensor, factor: float) -> Tensor:
    """(B, 2) normalised (w, h) of a box of width-to-height ratio ``aspect`` (B,) whose area is that of the box
    the search crop was cut around: the crop's side is ``factor`` times that box's sqrt(area).
    """
    root = aspect.float().sqrt()
    return torch.stack([root, 1.0 / root], dim=1) / factor


class CenterPredictor(nn.Module):
    """Score, offset and size maps from the search features; sizes from the config's ``embed_dim`` (input
    channels), ``head_channels`` and ``feat_size``.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        inplanes, channels = config.embed_dim, config.head_channels
        self.feat_size = config.feat_size
        self.size_prior = config.size_prior != "none"
        self.ctr = _tower(inplanes, channels, 1)
        self.offset = _tower(inplanes, channels, 2)
        self.size = _tower(inplanes, channels, 2)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        if self.size_prior:
            self.restart_size()

    def restart_size(self) -> None:
        """Zero the size tower's output layer, so every position predicts the reference box: the start of a
        model with ``size_prior`` (also after a warm start from a head without one, whose outputs meant sizes).
        """
        last = self.size[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def forward(self, feat: Tensor, size_ref: Optional[Tensor] = None) -> tuple[Tensor, Tensor, Tensor]:
        """The maps of ``feat`` (B, C, S, S): score (sigmoid, clamped 1e-4), size (normalised w, h), offset (raw).

        ``size_ref`` (B, 2) is the reference box of ``size_prior`` (``size_reference``); without it, a square
        target at OSTrack's 4x context. A head without the prior ignores it.
        """
        score = self.ctr(feat).sigmoid().clamp(1e-4, 1 - 1e-4)
        raw = self.size(feat)
        if self.size_prior:
            if size_ref is None:
                size_ref = feat.new_full((feat.shape[0], 2), 0.25)
            log_change = raw.clamp(-LOG_SIZE_RANGE, LOG_SIZE_RANGE)
            size = (size_ref.to(raw.dtype)[:, :, None, None] * log_change.exp()).clamp(1e-4, 1.0)
        else:
            size = raw.sigmoid().clamp(1e-4, 1 - 1e-4)
        return score, size, self.offset(feat)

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
