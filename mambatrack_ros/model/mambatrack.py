"""MambaTrack: MLLE enhancer, Vim encoder over [template; search], Mamba language branch, CMM, center head.

`enhance` is separate from `forward` because the tracking runtime decides per video (or frame) whether
to enhance, as the authors did ("we manually set thresholds..."); `forward` takes crops either way.
"""
from __future__ import annotations

import logging
from typing import Optional

import torch
from torch import Tensor, nn

from .ban import BanBox, load_nanotrack_head
from .cmm import CrossModalMamba
from .head import CenterPredictor
from .language import LanguageEncoder
from .mlle import MLLE
from .presets import ModelConfig
from .tokenizer import make_tokenizer
from .vim import VisionMambaEncoder, build_encoder

log = logging.getLogger(__name__)


class MambaTrack(nn.Module):
    """The parts are built by ``build_model`` (as OSTrack's ``build_ostrack``) and passed in.

    Every part takes the `ModelConfig` and reads the sizes it needs (a part that is chosen, such as the
    encoder's stem, is built by the builder and passed in as well), so a new size reaches its part without
    changing a builder's call.
    """

    def __init__(self, config: ModelConfig, mlle: MLLE, backbone: VisionMambaEncoder, language: LanguageEncoder,
                 cmm: CrossModalMamba, head: CenterPredictor, box: BanBox | None = None) -> None:
        super().__init__()
        self.config = config
        self.tokenizer = make_tokenizer(config.tokenizer, config.tokenizer_path, config.lm_vocab)
        self._truncated: set[str] = set()  # prompts already warned about: training re-tokenizes every batch
        self.mlle = mlle
        self.backbone = backbone
        self.language = language
        self.cmm = cmm
        self.head = head
        self.box = box  # ``box: ban`` (or ``center+ban``): the size and offset maps (or half of them); None: the head's
        self.fuse_runner: nn.Module | None = None  # ``fuse`` as onnxruntime runs it, set by ``onnx_parts``

    # language ------------------------------------------------------------------------------------------
    def tokenize(self, prompts: list[str], device: torch.device | str = "cpu") -> tuple[Tensor, Tensor]:
        """Right-padded ids (B, T) and lengths (B,), truncated to `max_prompt_tokens` (logged)."""
        limit = self.config.max_prompt_tokens
        encoded = []
        for text in prompts:
            ids = self.tokenizer.encode(text)
            if len(ids) > limit:
                if text not in self._truncated:
                    if len(self._truncated) >= 256:
                        self._truncated.clear()
                    self._truncated.add(text)
                    log.warning("prompt has %d tokens, keeping the first max_prompt_tokens=%d: %.60r",
                                len(ids), limit, text)
                ids = ids[:limit]
            encoded.append(ids)
        width = max([len(ids) for ids in encoded] + [0])
        token_ids = torch.zeros(len(encoded), width, dtype=torch.long)
        for row, ids in enumerate(encoded):
            token_ids[row, : len(ids)] = torch.tensor(ids, dtype=torch.long)
        lengths = torch.tensor([len(ids) for ids in encoded], dtype=torch.long)
        return token_ids.to(device), lengths.to(device)

    def encode_text(self, token_ids: Tensor, lengths: Optional[Tensor] = None) -> Tensor:
        """H_t (B, embed_dim) from right-padded token ids (B, T); once per prompt change, not per frame."""
        return self.language(token_ids, lengths)

    def encode_prompt(self, prompt: str, device: torch.device | str = "cpu") -> Tensor:
        """H_t (1, embed_dim) for one prompt. An empty prompt gives the [CLS]-only feature; pass
        `text_feat=None` to `forward` to track without language instead.
        """
        token_ids, lengths = self.tokenize([prompt], device)
        return self.encode_text(token_ids, lengths)

    # vision --------------------------------------------------------------------------------------------
    def enhance(self, images: Tensor) -> Tensor:
        """MLLE on RGB crops (B, 3, H, W) in [0, 1], any size -> enhanced, clamped to [0, 1]."""
        return self.mlle(images).clamp(0.0, 1.0)

    def template_features(self, template: Tensor) -> Tensor:
        """The template's stem features (B, C, 8, 8) from the RGB crop (B, 3, 128, 128) in [0, 1]: the part of
        the network that sees only the template, so a tracker runs it once per track, not every frame.
        """
        _check_crop("template", template, self.config.template_size)
        return self.backbone.stem(template)

    def forward(self, template: Tensor, search: Tensor, text_feat: Optional[Tensor] = None) -> dict[str, Tensor]:
        """Crops in, maps out: template (B, 3, 128, 128), search (B, 3, 256, 256) RGB in [0, 1] (the stem
        normalises them); text_feat (B, C) or None.

        Returns score_map (B, 1, S, S) after sigmoid, size_map and offset_map (B, 2, S, S), and
        pred_boxes (B, 4) = (cx, cy, w, h) normalised to the search crop.
        """
        return self.track(self.template_features(template), search, text_feat)

    def track(self, template_feat: Tensor, search: Tensor, text_feat: Optional[Tensor] = None) -> dict[str, Tensor]:
        """``forward`` with the template's stem features (``template_features``) given instead of its crop."""
        _check_crop("search", search, self.config.search_size)
        search_feat = self.backbone.stem(search)
        return self.maps(self.fuse(template_feat, search_feat, text_feat), template_feat, search_feat)

    def fuse(self, template_feat: Tensor, search_feat: Tensor, text_feat: Optional[Tensor] = None) -> Tensor:
        """The search features (B, C, S, S) the head reads, from both crops' stem features: the Vim layers over
        [template; search] with the matching aids, then the CMM with the prompt.
        """
        if self.fuse_runner is not None and text_feat is not None:
            return self.fuse_runner(template_feat, search_feat, text_feat)
        cfg = self.config
        tokens = self.backbone.tokens(template_feat, search_feat)
        n_z = cfg.num_template_tokens
        fused = self.cmm(tokens[:, n_z:], tokens[:, :n_z], text_feat)
        s = cfg.feat_size
        return fused[:, : cfg.num_search_tokens].transpose(1, 2).reshape(-1, cfg.embed_dim, s, s)

    def maps(self, feat: Tensor, template_feat: Tensor, search_feat: Tensor) -> dict[str, Tensor]:
        """``track``'s output from the fused search features (B, C, S, S): the centre head's score map, the size
        and offset maps of ``box`` (the centre head's, the ``ban`` box branch's on the stem maps, or both fused) and the
        box at the score's peak.
        """
        score = self.head(feat)
        if self.box is None:
            size, offset = self.head.box_maps(feat)
        else:
            size, offset = self.box(template_feat, search_feat).split(2, dim=1)
            if "center" in self.config.box_parts:
                size, offset = self._fuse_boxes(*self.head.box_maps(feat), size, offset)
        return {"score_map": score, "size_map": size, "offset_map": offset,
                "pred_boxes": self.head.cal_bbox(score, size, offset)}

    def _fuse_boxes(self, head_size: Tensor, head_offset: Tensor, ban_size: Tensor,
                    ban_offset: Tensor) -> tuple[Tensor, Tensor]:
        """``center+ban``: per cell, the branch's box where the two boxes' sizes agree, the centre head's where
        they do not. Why: the branch, trained upstream on millions of pairs, sizes real targets better (+0.04-0.06
        AUC on the held-out real pair in every try), but fails on targets unlike its data (the generated night
        vehicles, stretched copies), and there it disagrees with the head trained here. The weight is smooth, so a
        small change of either size never flips the box.
        """
        ratio = torch.log(ban_size / head_size)
        weight = torch.exp(-(ratio.abs().amax(1, keepdim=True) / self.config.box_agreement) ** 2)
        return head_size * torch.exp(weight * ratio), head_offset + weight * (ban_offset - head_offset)


def _check_crop(name: str, img: Tensor, size: int) -> None:
    if img.dim() != 4 or img.shape[1] != 3 or tuple(img.shape[-2:]) != (size, size):
        raise ValueError(f"MambaTrack.forward: {name} has shape {tuple(img.shape)}, expected (B, 3, {size}, {size})")


def build_model(config: ModelConfig) -> MambaTrack:
    """The parts ``config`` names, freshly initialised (pretrained weights are loaded afterwards)."""
    return MambaTrack(config, mlle=MLLE(config), backbone=build_encoder(config), language=LanguageEncoder(config),
                      cmm=CrossModalMamba(config), head=CenterPredictor(config),
                      box=BanBox(config) if "ban" in config.box_parts else None)


def with_box_branch(model: MambaTrack, path: str, agreement: float) -> MambaTrack:
    """A copy of centre-box `model` (same weights, eval mode) with NanoTrack v3's box branch from `path`
    (``nanotrackv3.pth``) added and fused by agreement (``box: center+ban``), read through the model's own stem
    projection: the branch as upstream trained it, untrained here.
    """
    if model.box is not None:
        raise ValueError(f"with_box_branch: the model already has box {model.config.box!r}")
    out = build_model(model.config.replace(box="center+ban", box_agreement=agreement))
    result = out.load_state_dict(model.state_dict(), strict=False)
    if result.unexpected_keys or any(not key.startswith("box.") for key in result.missing_keys):
        raise ValueError(f"with_box_branch: the model's weights do not fit its own config with a box branch: "
                         f"{result.unexpected_keys[:3]} {result.missing_keys[:3]}")
    load_nanotrack_head(out.box.branch, path, out.backbone.stem.neck)
    return out.to(next(model.parameters()).device).eval()


def with_mlle_scale(model: MambaTrack, scale: int) -> MambaTrack:
    """A copy of `model` (same weights, eval mode) whose enhancer runs at `mlle_scale=scale`: compares the
    cheap path with the full one on one checkpoint, e.g. one stored before the field existed.
    """
    out = build_model(model.config.replace(mlle_scale=scale))
    out.load_state_dict(model.state_dict())
    return out.to(next(model.parameters()).device).eval()
