"""Vision Mamba (Vim) encoder over the joint [template; search] token sequence, and the Vim-S loader.

As in Mamba_FETrack (MambaTrack's code base): one shared stem (Vim-S's 16x16 patch embedding in the paper's
preset), separate learned position embeddings for template (8x8) and search (16x16), no cls token, one
bidirectional scan over the 320 tokens.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .ban import BanMatch
from .mamba import BiMambaMixer, Block, RMSNorm, init_mamba_weights, run_blocks
from .presets import ModelConfig
from .stems import PatchStem, PixelwiseMatch, build_stem
from .weights_io import CheckpointError, load_into, read_file, state_dict_from

log = logging.getLogger(__name__)


class VisionMambaEncoder(nn.Module):
    """H_z, H_x = Vim([stem(z) + pos_z; stem(x) + pos_x (+ match(z, x) + ban(z, x))]); returns all Nz + Nx normed
    tokens.

    ``stem(z)`` is passed in: the template does not change within a track, so a tracker computes it once.

    The stem (``stems.build_stem``) and the optional matching aids (``PixelwiseMatch``, ``ban.BanMatch``) are
    built by ``build_model`` and passed in.
    """

    def __init__(self, config: ModelConfig, stem: nn.Module, match: nn.Module | None = None,
                 ban: nn.Module | None = None) -> None:
        super().__init__()
        dim = config.embed_dim
        self.num_template_tokens = config.num_template_tokens
        self.stem = stem
        self.match = match
        self.ban = ban
        self.pos_embed_z = nn.Parameter(torch.zeros(1, config.num_template_tokens, dim))
        self.pos_embed_x = nn.Parameter(torch.zeros(1, config.num_search_tokens, dim))
        # Vim's inter_dpr: rates rise linearly to drop_path; block i gets rate i-1 (it drops the incoming add)
        rates = [config.drop_path * i / max(config.depth - 1, 1) for i in range(config.depth)]
        drop = [0.0] + rates[:-1]
        self.layers = nn.ModuleList(
            Block(dim, BiMambaMixer(dim, config.d_state, config.d_conv, config.expand, divide_out=True), p)
            for p in drop
        )
        self.norm_f = RMSNorm(dim)
        self._init_weights(config.depth)

    def _init_weights(self, depth: int) -> None:
        """Vim: lecun-normal patch conv, trunc-normal(.02) position embeddings, mamba init for the layers."""
        if isinstance(self.stem, PatchStem):
            proj = self.stem.proj
            nn.init.trunc_normal_(proj.weight, std=math.sqrt(1.0 / proj.weight[0].numel()) / 0.87962566103423978)
            nn.init.zeros_(proj.bias)
        nn.init.trunc_normal_(self.pos_embed_z, std=0.02)
        nn.init.trunc_normal_(self.pos_embed_x, std=0.02)
        init_mamba_weights(self.layers, depth)

    def forward(self, feat_z: Tensor, search: Tensor) -> Tensor:
        """``feat_z``: the template's stem features (``stem(template)``, computed once per track); ``search``:
        the RGB crop in [0, 1] (the stem normalises it as it needs).
        """
        return self.tokens(feat_z, self.stem(search))

    def tokens(self, feat_z: Tensor, feat_x: Tensor) -> Tensor:
        """``forward`` with the search crop's stem features given, for a caller that reads them too."""
        z = feat_z.flatten(2).transpose(1, 2) + self.pos_embed_z
        x = feat_x.flatten(2).transpose(1, 2) + self.pos_embed_x
        if self.match is not None:
            x = x + self.match(feat_z, feat_x)
        if self.ban is not None:
            x = x + self.ban(feat_z, feat_x)
        return run_blocks(self.layers, self.norm_f, torch.cat([z, x], dim=1))


def build_encoder(config: ModelConfig) -> VisionMambaEncoder:
    """The encoder with the stem and matching aids ``config`` names (freshly initialised)."""
    aids = config.match_aids
    match = PixelwiseMatch(config.num_template_tokens, config.embed_dim) if "pixelwise" in aids else None
    ban = BanMatch(config.embed_dim) if "ban" in aids else None
    return VisionMambaEncoder(config, build_stem(config.stem, config.stride, config.embed_dim), match, ban)


def _patch_grid(pos_embed: Tensor, path: str | Path) -> Tensor:
    """The square grid of patch position embeddings (1, C, S, S) from a Vim `pos_embed`.

    Vim's middle-cls-token models insert the cls token at index M // 2 of the M patches *before* adding
    pos_embed, so the cls slot is pos_embed[:, M // 2] (98 of 197), not index 0 as in ViT/OSTrack.
    """
    n = pos_embed.shape[1]
    side = math.isqrt(n)
    if side * side == n:
        patches = pos_embed
    else:
        side = math.isqrt(n - 1)
        if side * side != n - 1:
            raise CheckpointError(f"{path}: pos_embed has {n} tokens, neither a square grid nor grid + 1 cls")
        middle = (n - 1) // 2
        patches = torch.cat([pos_embed[:, :middle], pos_embed[:, middle + 1:]], dim=1)
    return patches.reshape(1, side, side, -1).permute(0, 3, 1, 2).float()


def _resize_grid(grid: Tensor, tokens: int) -> Tensor:
    side = math.isqrt(tokens)
    out = F.interpolate(grid, size=(side, side), mode="bicubic", align_corners=False)
    return out.flatten(2).transpose(1, 2)


def load_vim_weights(model: nn.Module, path: str | Path) -> None:
    """Load a hustvl Vim checkpoint (dict key `model`) into the visual encoder of `model`.

    `model` is a `MambaTrack` or a `VisionMambaEncoder`. The 14x14 patch position embeddings are
    interpolated (bicubic, as OSTrack's finetune) to the template and search grids. A checkpoint deeper
    than the model fills its first layers (logged); one shallower, or any shape mismatch, is an error.
    The classifier head and cls token are not used by the tracker and are skipped.
    """
    encoder = getattr(model, "backbone", model)
    if not isinstance(encoder, VisionMambaEncoder):
        raise TypeError(f"load_vim_weights: expected a MambaTrack or VisionMambaEncoder, got {type(model).__name__}")
    if not isinstance(encoder.stem, PatchStem):
        raise TypeError(f"load_vim_weights: Vim's patch embedding needs the 'patch' stem, this model has "
                        f"{type(encoder.stem).__name__}")
    state = state_dict_from(read_file(path), path, keys=("model",))
    if "pos_embed" not in state:
        raise CheckpointError(f"{path}: no 'pos_embed' key; is this a Vim checkpoint?")
    depth = len(encoder.layers)
    mapped: dict[str, Tensor] = {}
    skipped: list[str] = []
    for key, value in state.items():
        if key.startswith("layers."):
            if int(key.split(".")[1]) < depth:
                mapped[key] = value
            else:
                skipped.append(key)
        elif key.startswith("patch_embed."):
            mapped["stem." + key.removeprefix("patch_embed.")] = value
        elif key.startswith("norm_f."):
            mapped[key] = value
        elif key != "pos_embed":
            skipped.append(key)
    grid = _patch_grid(state["pos_embed"], path)
    mapped["pos_embed_z"] = _resize_grid(grid, encoder.pos_embed_z.shape[1])
    mapped["pos_embed_x"] = _resize_grid(grid, encoder.pos_embed_x.shape[1])
    load_into(encoder, mapped, path, "Vim weights into the visual encoder")
    log.info("loaded Vim weights from %s into %d layers (%d file keys not used, e.g. %s)",
             path, depth, len(skipped), skipped[:3])
