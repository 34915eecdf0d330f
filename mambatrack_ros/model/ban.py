"""NanoTrack v3's pretrained matching head (its BAN head) as a matching aid on the search tokens.

Why: the Vim layers, CMM and centre head are trained here on a few real sequences, and they learn to match
less well than NanoTrack's head, which was trained for tracking on millions of pairs. ``BanMatch`` runs that
head on the template and search stem maps and hands its output (the classification and box towers' features,
the foreground logit and the log box distances of every position) to the search tokens through one linear
layer, zero at the start, so a model warm-started from one without it begins exactly where that one was.

``BanHead`` is written to upstream's key layout (``corr_dw_reg``, ``cls_tower.N``, ... of ``ban_head.*`` in
HonglinChu/SiamTrackers ``nanotrack/models/head/ban_v3.py``, Apache-2.0), so ``load_nanotrack_head`` copies
the file as is. Its depth-wise correlation unfolds the search map instead of upstream's grouped convolution over the
batch, so the ONNX export keeps a dynamic batch.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .presets import ModelConfig
from .stems import NANOTRACK_V3_CHANNELS, RunningStatsBatchNorm, upstream_state
from .weights_io import CheckpointError, load_into

CORRELATION_CHANNELS = 64  # upstream's pixel-wise correlation: one channel per position of the 8x8 template
TOWER_LAYERS = 6
KERNEL_SIDE = 4  # the template's centre crop the depth-wise correlation slides
BAN_FEATURES = 2 * NANOTRACK_V3_CHANNELS + 1 + 4  # both towers, the foreground logit, log box distances


def _pointwise(channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(channels, channels, 1), nn.BatchNorm2d(channels))


class DepthwiseCorrelation(nn.Module):
    """Upstream ``DepthwiseXCorr``: the template's centre 4x4 slid over the search map (padding 1).

    The sliding is one depthwise convolution with fixed one-hot kernels that lays each search position's 4x4
    neighbourhood out along channels, then a product with the template kernel summed over those 16: three ops
    whatever the batch, where a loop over the 16 offsets costs 32 (in onnxruntime the whole aid ran about 10 %
    faster at batch 1 and 30 % at a re-detection batch of 3).
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv_kernel = _pointwise(channels)
        self.conv_search = _pointwise(channels)
        side = KERNEL_SIDE
        unfold = torch.eye(side * side).reshape(side * side, 1, side, side).repeat(channels, 1, 1, 1)
        self.register_buffer("unfold", unfold, persistent=False)  # not in state dicts: upstream's keys stay

    def forward(self, feat_z: Tensor, feat_x: Tensor) -> Tensor:
        lo = (feat_z.shape[-1] - KERNEL_SIDE) // 2  # upstream's crop: rows and columns 2..5 of the 8x8 map
        kernel = self.conv_kernel(feat_z[:, :, lo:lo + KERNEL_SIDE, lo:lo + KERNEL_SIDE])
        search = self.conv_search(feat_x)
        batch, channels = search.shape[:2]
        patches = F.conv2d(search, self.unfold, padding=1, groups=channels)
        taps = KERNEL_SIDE * KERNEL_SIDE
        patches = patches.reshape(batch, channels, taps, *patches.shape[-2:])
        return (patches * kernel.reshape(batch, channels, taps, 1, 1)).sum(2)


class ChannelAttention(nn.Module):
    """Upstream ``CAModule``: squeeze-excite with a 1x1-conv bottleneck of full width."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.fc1 = nn.Conv2d(channels, channels, 1)
        self.fc2 = nn.Conv2d(channels, channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        return x * torch.sigmoid(self.fc2(F.relu(self.fc1(x.mean(dim=(2, 3), keepdim=True)))))


class PixelwiseCorrelation(nn.Module):
    """Upstream ``PixelwiseXCorr``: each search position's dot product with the 64 template positions."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.CA_layer = ChannelAttention(CORRELATION_CHANNELS)
        self.conv_kernel = _pointwise(channels)
        self.conv_search = _pointwise(channels)
        c = CORRELATION_CHANNELS
        self.conv = nn.Sequential(nn.Conv2d(c, c, 2, groups=c, bias=False), nn.BatchNorm2d(c), nn.ReLU6(),
                                  nn.Conv2d(c, c, 1), nn.BatchNorm2d(c))

    def forward(self, feat_z: Tensor, feat_x: Tensor) -> Tensor:
        kernel = self.conv_kernel(feat_z).flatten(2)  # (B, C, Nz)
        search = self.conv_search(feat_x)
        b, _, h, w = search.shape
        corr = torch.bmm(kernel.transpose(1, 2), search.flatten(2)).view(b, -1, h, w)
        return self.conv(self.CA_layer(corr))


def _tower(channels: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for _ in range(TOWER_LAYERS):
        layers += [nn.Conv2d(channels, channels, 3, padding=1, groups=channels, bias=False),
                   nn.BatchNorm2d(channels), nn.ReLU6(),
                   nn.Conv2d(channels, channels, 1, bias=False), nn.BatchNorm2d(channels)]
    return nn.Sequential(*layers)


class BoxBranch(RunningStatsBatchNorm):
    """The box half of NanoTrack v3's head: (template 8x8, search 16x16 maps) -> its box tower (B, C, 15, 15).

    Its BatchNorms keep upstream's running statistics, as the stem's do.
    """

    CORRELATIONS: tuple[str, ...] = ("corr_dw_reg", "corr_pw_reg")  # the modules that read the backbone maps

    def __init__(self, channels: int = NANOTRACK_V3_CHANNELS) -> None:
        super().__init__()
        self.corr_dw_reg = DepthwiseCorrelation(channels)
        self.corr_pw_reg = PixelwiseCorrelation(channels)
        self.bbox_tower = _tower(channels)
        self.bbox_pred = nn.Sequential(nn.Conv2d(channels, 4, 1))
        self.down_reg = nn.Sequential(nn.Conv2d(channels + CORRELATION_CHANNELS, channels, 1))

    def box_tower(self, feat_z: Tensor, feat_x: Tensor) -> Tensor:
        reg = self.down_reg(torch.cat([self.corr_pw_reg(feat_z, feat_x), self.corr_dw_reg(feat_z, feat_x)], 1))
        return self.bbox_tower(reg)


class BanHead(BoxBranch):
    """NanoTrack v3's head: (template 8x8, search 16x16 backbone maps) -> towers, logits, box distances (15x15)."""

    CORRELATIONS = BoxBranch.CORRELATIONS + ("corr_dw_cls", "corr_pw_cls")

    def __init__(self, channels: int = NANOTRACK_V3_CHANNELS) -> None:
        super().__init__(channels)
        self.corr_dw_cls = DepthwiseCorrelation(channels)
        self.corr_pw_cls = PixelwiseCorrelation(channels)
        self.cls_tower = _tower(channels)
        self.cls_logits = nn.Sequential(nn.Conv2d(channels, 2, 1))
        self.down_cls = nn.Sequential(nn.Conv2d(channels + CORRELATION_CHANNELS, channels, 1))

    def class_tower(self, feat_z: Tensor, feat_x: Tensor) -> Tensor:
        cls = self.down_cls(torch.cat([self.corr_pw_cls(feat_z, feat_x), self.corr_dw_cls(feat_z, feat_x)], 1))
        return self.cls_tower(cls)

    def towers(self, feat_z: Tensor, feat_x: Tensor) -> tuple[Tensor, Tensor]:
        """The classification and box towers' output maps (B, C, 15, 15)."""
        return self.class_tower(feat_z, feat_x), self.box_tower(feat_z, feat_x)

    def forward(self, feat_z: Tensor, feat_x: Tensor) -> tuple[Tensor, Tensor]:
        """Upstream's outputs: logits (B, 2, 15, 15) (background, foreground) and exp'd box distances (B, 4, ...)."""
        cls, reg = self.towers(feat_z, feat_x)
        return self.cls_logits(cls), torch.exp(self.bbox_pred(reg))


def _on_tokens(maps: Tensor) -> Tensor:
    """The head's 15x15 grid lies between the 16x16 tokens (its cells are centred on the tokens' corners): each
    token takes the mean of the up to four cells around it.
    """
    return F.avg_pool2d(F.pad(maps, (1, 1, 1, 1), mode="replicate"), 2, stride=1)


class BanBox(nn.Module):
    """NanoTrack v3's box regression on the stem maps, as the centre head's size and offset maps (``box: ban``).

    Why: the centre head's size tower, trained here on 15 real sequences, gives boxes near the training targets'
    shapes; upstream's box branch was trained on millions of pairs. Each cell's box (its point minus / plus the
    four distances, as upstream decodes it) is averaged onto the tokens corner by corner, then written as the
    size (normalised to the crop) and the offset of its centre from the token, so the tracker and the losses read
    it as they read the centre head's. One (B, 4, S, S) tensor out: size then offset, one ONNX output.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.branch = BoxBranch()
        self.search_size, self.feat_size = config.search_size, config.feat_size
        cells = self.feat_size - 1
        points = (torch.arange(cells, dtype=torch.float32) - cells // 2) * config.stride + config.search_size / 2
        self.register_buffer("points", torch.stack(torch.meshgrid(points, points, indexing="xy"))[None],
                             persistent=False)  # (1, 2, 15, 15): x, y of each cell in crop pixels
        tokens = torch.arange(self.feat_size, dtype=torch.float32)
        self.register_buffer("tokens", torch.stack(torch.meshgrid(tokens, tokens, indexing="xy"))[None],
                             persistent=False)

    def forward(self, feat_z: Tensor, feat_x: Tensor) -> Tensor:
        dist = torch.exp(self.branch.bbox_pred(self.branch.box_tower(feat_z, feat_x)))
        corners = _on_tokens(torch.cat([self.points - dist[:, :2], self.points + dist[:, 2:]], 1) / self.search_size)
        size = (corners[:, 2:] - corners[:, :2]).clamp(1e-4, 1.0)
        offset = 0.5 * (corners[:, :2] + corners[:, 2:]) * self.feat_size - self.tokens
        return torch.cat([size, offset], 1)


class BanMatch(nn.Module):
    """``BanHead`` on the stem maps -> a (B, Hx * Wx, dim) offset for the search tokens (zero at the start)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.head = BanHead()
        self.proj = nn.Linear(BAN_FEATURES, dim)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, feat_z: Tensor, feat_x: Tensor) -> Tensor:
        cls, reg = self.head.towers(feat_z, feat_x)
        logits = self.head.cls_logits(cls)
        maps = torch.cat([cls, reg, logits[:, 1:] - logits[:, :1], self.head.bbox_pred(reg)], dim=1)
        return self.proj(_on_tokens(maps).flatten(2).transpose(1, 2))


def load_nanotrack_head(head: BoxBranch, path: str | Path, neck: nn.Sequential | None = None) -> None:
    """Copy NanoTrack v3's ``ban_head.*`` (``nanotrackv3.pth``) into ``head``: a whole ``BanHead`` (the ``ban``
    aid's) or the ``BoxBranch`` of ``box: ban``, which takes the box half.

    Upstream's head reads the backbone's output; ours reads the stem's, which has a learned 1x1 conv + BN
    (``neck``) after the backbone. Given that ``neck``, its inverse is folded into the head's first 1x1
    convolutions, so the head computes on the stem's maps exactly what upstream's computes on the backbone's.
    """
    mapped = {key.removeprefix("ban_head."): value for key, value in upstream_state(path).items()
              if key.startswith("ban_head.")}
    if not mapped:
        raise CheckpointError(f"{path}: no 'ban_head.*' keys; is this a NanoTrack v3 state dict?")
    if not isinstance(head, BanHead):
        mapped = {key: value for key, value in mapped.items() if key.split(".")[0] in dict(head.named_children())}
    load_into(head, mapped, path, f"NanoTrack v3 head into {type(head).__name__}")
    if neck is not None:
        _fold_inverse(head, neck)


def _fold_inverse(head: BoxBranch, neck: nn.Sequential) -> None:
    """Make every 1x1 conv that reads the backbone map read ``neck(map)`` instead: W' = W A^-1, b' = b - W' c."""
    conv, bn = neck[0], neck[1]
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    a = scale[:, None] * conv.weight[:, :, 0, 0]
    c = bn.bias - scale * bn.running_mean + (scale * conv.bias if conv.bias is not None else 0.0)
    a_inv = torch.linalg.inv(a.double())
    with torch.no_grad():
        for name in head.CORRELATIONS:
            for part in ("conv_kernel", "conv_search"):
                first = getattr(getattr(head, name), part)[0]
                weight = first.weight[:, :, 0, 0].double() @ a_inv
                first.bias -= (weight @ c.double()).to(first.bias.dtype)
                first.weight.copy_(weight.to(first.weight.dtype)[:, :, None, None])
