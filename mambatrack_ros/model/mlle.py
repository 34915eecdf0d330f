"""MLLE, the Mamba-based low-light enhancer: illumination estimator + damage restorer (U-Net of IFSSM).

Follows the paper (I_lu = I * L_bar from the estimator, I_en = I_lu + DR(I_lu, F_lu)) with the module
details of Retinexformer / RetinexMamba (`Illumination_Estimator`, `Restorer`, `IFSSM` = IFA -> SS2D -> FFN).
Key names follow RetinexMamba's so its weights load with a rename. Choices where code and paper differ:
- RetinexMamba computes I_lu = I * L + I (light-up map as a residual gain); we keep that form, it is the
  paper's I * L_bar with L_bar = 1 + L, and it starts training at the identity.
- RetinexMamba gives each decoder level the state size of the level below it (a side effect of when it
  halves d_state); here both halves of a level share one d_state (16 / 32 / 64 for n_feat 40).
- Any input size: padded (replicate) to a multiple of 4 and cropped back.
- `mlle_scale` s > 1 (a speed choice, not the paper's): the estimator and the restorer run on the crop
  area-downscaled s times; their light-up map L and restorer residual are upsampled (bilinear) and applied
  to the full-resolution crop, I_en = I * (1 + up(L)) + up(DR). Retinex-style illumination is smooth, so it
  survives the round trip; the crop's own detail is kept at full resolution. s = 1 is the paper's path.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .mamba import a_log_init, dt_rank_for, init_dt_proj, ssm_scan
from .presets import ModelConfig


def channel_layer_norm(x: Tensor, norm: nn.LayerNorm) -> Tensor:
    """LayerNorm over dim 1 of (B, C, ...) with `norm`'s weight and bias, without moving channels last:
    torch's layer_norm over a handful of channels on 65536 rows is ~50x slower than these few ops.
    """
    mean = x.mean(1, keepdim=True)
    centred = x - mean
    var = centred.pow(2).mean(1, keepdim=True)
    shape = (1, -1) + (1,) * (x.dim() - 2)
    return centred * torch.rsqrt(var + norm.eps) * norm.weight.view(shape) + norm.bias.view(shape)


def pointwise(x: Tensor, linear: nn.Linear) -> Tensor:
    """`linear` applied to the channels of (B, C, H, W) (a 1x1 convolution)."""
    return F.conv2d(x, linear.weight[:, :, None, None], linear.bias)


class ChannelLayerNorm(nn.Module):
    """LayerNorm over the channels of (B, C, H, W) (RetinexMamba `WithBias_LayerNorm`, key `body`)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.body = nn.LayerNorm(dim, eps=1e-5)

    def forward(self, x: Tensor) -> Tensor:
        return channel_layer_norm(x, self.body)


class IlluminationAttention(nn.Module):
    """IFA's attention: queries from the illumination feature, keys/values from the image feature,
    attention across channels (Restormer-style, cost linear in pixels).
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.temperature = nn.Parameter(torch.ones(heads, 1, 1))
        self.kv = nn.Conv2d(dim, dim * 2, 1)
        self.kv_dwconv = nn.Conv2d(dim * 2, dim * 2, 3, padding=1, groups=dim * 2)
        self.q = nn.Conv2d(dim, dim, 1)
        self.q_dwconv = nn.Conv2d(dim, dim, 3, padding=1)
        self.project_out = nn.Conv2d(dim, dim, 1)

    def forward(self, x: Tensor, illu: Tensor) -> Tensor:
        b, c, h, w = x.shape
        k, v = self.kv_dwconv(self.kv(x)).chunk(2, dim=1)
        q = self.q_dwconv(self.q(illu))
        q, k, v = (t.reshape(b, self.heads, c // self.heads, h * w) for t in (q, k, v))
        attn = (F.normalize(q, dim=-1) @ F.normalize(k, dim=-1).transpose(-2, -1)) * self.temperature
        out = attn.softmax(dim=-1) @ v
        return self.project_out(out.reshape(b, c, h, w))


class GatedFeedForward(nn.Module):
    """IFA's gated-GELU depthwise feed-forward (expansion 2.66)."""

    def __init__(self, dim: int, expansion: float = 2.66) -> None:
        super().__init__()
        hidden = int(dim * expansion)
        self.project_in = nn.Conv2d(dim, hidden * 2, 1)
        self.dwconv = nn.Conv2d(hidden * 2, hidden * 2, 3, padding=1, groups=hidden * 2)
        self.project_out = nn.Conv2d(hidden, dim, 1)

    def forward(self, x: Tensor) -> Tensor:
        x1, x2 = self.dwconv(self.project_in(x)).chunk(2, dim=1)
        return self.project_out(F.gelu(x1) * x2)


class IFA(nn.Module):
    """Illumination fusion attention: R' = LN(R) + Attn(LN(R), LN(conv(S))); R'' = R' + FFN(LN(R'))."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(dim, dim, 1)
        self.norm1 = ChannelLayerNorm(dim)
        self.attn = IlluminationAttention(dim, heads)
        self.norm2 = ChannelLayerNorm(dim)
        self.ffn = GatedFeedForward(dim)

    def forward(self, x: Tensor, illu: Tensor) -> Tensor:
        if illu.shape[-2:] != x.shape[-2:]:
            illu = F.interpolate(illu, size=x.shape[-2:])
        x = self.norm1(x)
        x = x + self.attn(x, self.norm1(self.conv1(illu)))
        return x + self.ffn(self.norm2(x))


class SS2D(nn.Module):
    """VMamba's 2D selective scan: 4 directions (rows, columns, and both reversed), run as ONE scan call
    with 4 groups, summed back, LayerNorm, gated by SiLU(z). Kept channels-first (B, C, H, W) throughout.
    """

    def __init__(self, dim: int, d_state: int, expand: int = 2, d_conv: int = 3) -> None:
        super().__init__()
        self.d_inner = expand * dim
        self.d_state = d_state
        rank = dt_rank_for(dim)
        self.in_proj = nn.Linear(dim, 2 * self.d_inner, bias=False)
        self.conv2d = nn.Conv2d(self.d_inner, self.d_inner, d_conv, padding=(d_conv - 1) // 2, groups=self.d_inner)
        x_proj = [nn.Linear(self.d_inner, rank + 2 * d_state, bias=False) for _ in range(4)]
        self.x_proj_weight = nn.Parameter(torch.stack([p.weight for p in x_proj]).detach())
        dt_projs = [nn.Linear(rank, self.d_inner) for _ in range(4)]
        for p in dt_projs:
            init_dt_proj(p)
        self.dt_projs_weight = nn.Parameter(torch.stack([p.weight for p in dt_projs]).detach())
        self.dt_projs_bias = nn.Parameter(torch.stack([p.bias for p in dt_projs]).detach())
        self.A_logs = nn.Parameter(a_log_init(self.d_inner, d_state, copies=4))
        self.Ds = nn.Parameter(torch.ones(4 * self.d_inner))
        self.out_norm = nn.LayerNorm(self.d_inner)
        self.out_proj = nn.Linear(self.d_inner, dim, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        """(B, C, H, W) -> (B, C, H, W)."""
        b, _, h, w = x.shape
        length, d = h * w, self.d_inner
        x, z = pointwise(x, self.in_proj).chunk(2, dim=1)
        x = F.silu(self.conv2d(x))
        rows = x.flatten(2)
        cols = x.transpose(2, 3).flatten(2)
        xs = torch.stack([rows, cols, rows.flip(-1), cols.flip(-1)], dim=1).reshape(b, 4 * d, length)
        y = ssm_scan(xs, 4, self.x_proj_weight, self.dt_projs_weight, self.dt_projs_bias.reshape(-1),
                     self.A_logs, self.Ds).reshape(b, 4, d, length).float()
        cols_back = (y[:, 1] + y[:, 3].flip(-1)).reshape(b, d, w, h).transpose(2, 3)
        y = (y[:, 0] + y[:, 2].flip(-1)).reshape(b, d, h, w) + cols_back
        y = channel_layer_norm(y, self.out_norm).to(z.dtype) * F.silu(z)
        return pointwise(y, self.out_proj)


class PreNormFeedForward(nn.Module):
    """RetinexMamba's LN + conv FFN (1x1 up, GELU, depthwise 3x3, GELU, 1x1 down) on (B, C, H, W)."""

    def __init__(self, dim: int, mult: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.net = nn.Sequential(
            nn.Conv2d(dim, dim * mult, 1, bias=False), nn.GELU(),
            nn.Conv2d(dim * mult, dim * mult, 3, padding=1, bias=False, groups=dim * mult), nn.GELU(),
            nn.Conv2d(dim * mult, dim, 1, bias=False),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(channel_layer_norm(x, self.norm))


class IFSSM(nn.Module):
    """Illumination fusion state space model: per block y = IFA(x, illu); x = SS2D(y) + x; x = FFN(x) + x."""

    def __init__(self, dim: int, heads: int, num_blocks: int, d_state: int, expand: int, ffn_mult: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            nn.ModuleList([IFA(dim, heads), SS2D(dim, d_state, expand), PreNormFeedForward(dim, ffn_mult)])
            for _ in range(num_blocks)
        )

    def forward(self, x: Tensor, illu: Tensor) -> Tensor:
        for ifa, ss2d, ffn in self.blocks:
            x = ss2d(ifa(x, illu)) + x
            x = ffn(x) + x
        return x


class IlluminationEstimator(nn.Module):
    """(F_lu, L) from [I; mean_c(I)]: 1x1 fuse, 5x5 grouped conv (F_lu), 1x1 to the 3-channel map."""

    def __init__(self, n_feat: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(4, n_feat, 1)
        self.depth_conv = nn.Conv2d(n_feat, n_feat, 5, padding=2, groups=4)
        self.conv2 = nn.Conv2d(n_feat, 3, 1)

    def forward(self, img: Tensor) -> tuple[Tensor, Tensor]:
        feat = self.depth_conv(self.conv1(torch.cat([img, img.mean(dim=1, keepdim=True)], dim=1)))
        return feat, self.conv2(feat)


class Restorer(nn.Module):
    """Damage restorer: 3x3 embed; 2 x (IFSSM, 4x4/2 conv on features and on F_lu); IFSSM bottleneck;
    2 x (2x2 deconv, concat skip, 1x1, IFSSM); 3x3 out: the residual the caller adds to I_lu.
    """

    def __init__(self, n_feat: int, num_blocks: tuple[int, int, int], d_state: int, expand: int,
                 ffn_mult: int) -> None:
        super().__init__()
        self.embedding = nn.Conv2d(3, n_feat, 3, padding=1, bias=False)
        self.encoder_layers = nn.ModuleList()
        dim, state = n_feat, d_state
        for level in range(2):
            self.encoder_layers.append(nn.ModuleList([
                IFSSM(dim, dim // n_feat, num_blocks[level], state, expand, ffn_mult),
                nn.Conv2d(dim, dim * 2, 4, 2, 1, bias=False),
                nn.Conv2d(dim, dim * 2, 4, 2, 1, bias=False),
            ]))
            dim, state = dim * 2, state * 2
        self.bottleneck = IFSSM(dim, dim // n_feat, num_blocks[2], state, expand, ffn_mult)
        self.decoder_layers = nn.ModuleList()
        for level in (1, 0):
            dim, state = dim // 2, state // 2
            self.decoder_layers.append(nn.ModuleList([
                nn.ConvTranspose2d(dim * 2, dim, 2, 2),
                nn.Conv2d(dim * 2, dim, 1, bias=False),
                IFSSM(dim, dim // n_feat, num_blocks[level], state, expand, ffn_mult),
            ]))
        self.mapping = nn.Conv2d(n_feat, 3, 3, padding=1, bias=False)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)

    def forward(self, x: Tensor, illu: Tensor) -> Tensor:
        fea = self.embedding(x)
        skips, illus = [], []
        for block, down, illu_down in self.encoder_layers:
            fea = block(fea, illu)
            skips.append(fea)
            illus.append(illu)
            fea, illu = down(fea), illu_down(illu)
        fea = self.bottleneck(fea, illu)
        for up, fuse, block in self.decoder_layers:
            fea = fuse(torch.cat([up(fea), skips.pop()], dim=1))
            fea = block(fea, illus.pop())
        return self.mapping(fea)


class MLLE(nn.Module):
    """I_en = I_lu + DR(I_lu, F_lu), (I_lu, F_lu) = IE(I, L_p). Unclamped output (for training losses)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.scale = config.mlle_scale
        self.estimator = IlluminationEstimator(config.mlle_n_feat)
        self.restorer = Restorer(config.mlle_n_feat, config.mlle_num_blocks, config.mlle_d_state,
                                 config.mlle_expand, config.mlle_ffn_mult)

    def maps(self, img: Tensor) -> tuple[Tensor, Tensor]:
        """(L, DR residual) of img (B, 3, H, W), any H, W: I_en = img * L + img + residual."""
        h, w = img.shape[-2:]
        ph, pw = (-h) % 4, (-w) % 4
        if ph or pw:
            img = F.pad(img, (0, pw, 0, ph), mode="replicate")
        illu_fea, illu_map = self.estimator(img)
        residual = self.restorer(img * illu_map + img, illu_fea)
        return illu_map[..., :h, :w], residual[..., :h, :w]

    def forward(self, img: Tensor) -> Tensor:
        """The enhanced ``img``: (B, 3, H, W) in [0, 1], any H, W -> (B, 3, H, W)."""
        if self.scale == 1:
            illu_map, residual = self.maps(img)
        else:
            size = img.shape[-2:]
            if size[0] % self.scale == 0 and size[1] % self.scale == 0:
                small = F.avg_pool2d(img, self.scale)  # area resampling at this factor, which ONNX can export
            else:
                small = F.interpolate(img, size=[math.ceil(n / self.scale) for n in size], mode="area")
            both = F.interpolate(torch.cat(self.maps(small), dim=1), size=size, mode="bilinear",
                                 align_corners=False)
            illu_map, residual = both.chunk(2, dim=1)
        return img * illu_map + img + residual
