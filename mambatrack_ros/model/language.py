"""Language branch: a Mamba language model (mamba-130m layout) read out at a learnable [CLS] token.

The paper puts [CLS] at the beginning of the prompt. In a causal Mamba the first position sees nothing
after it, so its output would not depend on the text at all; we append the learnable [CLS] at the END,
where it has seen the whole prompt, and read H_t there. H_t is projected to the visual width.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import torch
from torch import Tensor, nn

from .mamba import Block, MambaMixer, RMSNorm, init_mamba_weights, run_blocks
from .presets import ModelConfig
from .weights_io import load_into, read_file, state_dict_from

log = logging.getLogger(__name__)


class MambaBackbone(nn.Module):
    """mamba_ssm `MixerModel` (keys `embedding`, `layers.N.{norm,mixer}`, `norm_f`)."""

    def __init__(self, d_model: int, n_layer: int, vocab: int, d_state: int) -> None:
        super().__init__()
        self.embedding = nn.Embedding(vocab, d_model)
        self.layers = nn.ModuleList(Block(d_model, MambaMixer(d_model, d_state)) for _ in range(n_layer))
        self.norm_f = RMSNorm(d_model)
        init_mamba_weights(self, n_layer)

    def forward_embeddings(self, embeddings: Tensor) -> Tensor:
        return run_blocks(self.layers, self.norm_f, embeddings)


class MambaLM(nn.Module):
    """The `backbone.*` half of `MambaLMHeadModel`; the tied lm_head is not needed for encoding."""

    def __init__(self, d_model: int, n_layer: int, vocab: int, d_state: int) -> None:
        super().__init__()
        self.backbone = MambaBackbone(d_model, n_layer, vocab, d_state)


class LanguageEncoder(nn.Module):
    """token ids -> H_t (B, embed_dim): LM over [tokens; CLS], CLS output, Linear to the visual width."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.lm = MambaLM(config.lm_d_model, config.lm_layers, config.lm_vocab, config.lm_d_state)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, config.lm_d_model))
        nn.init.normal_(self.cls_token, std=0.02)
        self.proj = nn.Linear(config.lm_d_model, config.embed_dim)
        if config.freeze_language:  # the paper freezes mamba-130m; [CLS] and proj still learn
            self.lm.requires_grad_(False)

    def forward(self, token_ids: Tensor, lengths: Optional[Tensor] = None) -> Tensor:
        """token_ids (B, T) right-padded; lengths (B,) real token counts (default: all T)."""
        batch, length = token_ids.shape
        if lengths is None:
            lengths = torch.full((batch,), length, dtype=torch.long, device=token_ids.device)
        vocab = self.lm.backbone.embedding.num_embeddings
        if token_ids.numel() and not token_ids.is_meta and (int(token_ids.min()) < 0 or int(token_ids.max()) >= vocab):
            raise ValueError(f"token_ids out of range [0, {vocab}): min {int(token_ids.min())}, "
                             f"max {int(token_ids.max())}")
        emb = self.lm.backbone.embedding(token_ids)
        emb = torch.cat([emb, emb.new_zeros(batch, 1, emb.shape[-1])], dim=1)
        at_cls = torch.arange(length + 1, device=emb.device)[None] == lengths[:, None]
        emb = torch.where(at_cls[..., None], self.cls_token.to(emb.dtype), emb)
        hidden = self.lm.backbone.forward_embeddings(emb)
        return self.proj(hidden[torch.arange(batch, device=emb.device), lengths])


def load_mamba_lm_weights(model: nn.Module, path: str | Path) -> None:
    """Load a state-spaces mamba checkpoint (e.g. mamba-130m `pytorch_model.bin`) into the language model.

    `model` is a `MambaTrack`, `LanguageEncoder` or `MambaLM`. Accepts the original key names
    (`backbone.embedding.weight`) and the Hugging Face port's (`backbone.embeddings.weight`); the tied
    `lm_head.weight` is skipped. A deeper checkpoint fills the model's first layers (logged).
    """
    lm = model
    if hasattr(lm, "language"):
        lm = lm.language
    if isinstance(lm, LanguageEncoder):
        lm = lm.lm
    if not isinstance(lm, MambaLM):
        raise TypeError(f"load_mamba_lm_weights: expected MambaTrack, LanguageEncoder or MambaLM, "
                        f"got {type(model).__name__}")
    state = state_dict_from(read_file(path), path)
    depth = len(lm.backbone.layers)
    mapped: dict[str, Tensor] = {}
    skipped: list[str] = []
    for key, value in state.items():
        key = key.replace("backbone.embeddings.", "backbone.embedding.")
        if key.startswith("backbone.layers.") and int(key.split(".")[2]) >= depth:
            skipped.append(key)
        elif key == "lm_head.weight":
            skipped.append(key)
        else:
            mapped[key] = value
    load_into(lm, mapped, path, "Mamba LM weights into the language encoder")
    log.info("loaded Mamba LM weights from %s into %d layers (%d file keys not used)", path, depth, len(skipped))
