"""Model configurations: the paper's sizes and a small real-time preset of the same structure.

A `ModelConfig` is stored in every checkpoint, so a model can always be rebuilt exactly as it was trained.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

STEMS = ("patch", "nanotrack_v3")
MATCHES = ("none", "pixelwise", "ban", "pixelwise+ban")
BOXES = ("center", "ban", "center+ban")


@dataclass(frozen=True)
class ModelConfig:
    """Every size that shapes a parameter. Defaults are the paper's (Vim-S, mamba-130m, MLLE 40/[1,2,2])."""

    preset: str = "paper"
    # crops and patches (OSTrack / Mamba_FETrack: template 128, search 256, patch 16)
    template_size: int = 128
    search_size: int = 256
    stride: int = 16
    # visual stem: "patch" (Vim-S's 16x16 patch embedding) or "nanotrack_v3" (pretrained MobileNetV3, 96 ch);
    # match: "none", "pixelwise" (template-search cosine similarity added to the search tokens), "ban" (NanoTrack
    # v3's pretrained head's maps added to them; nanotrack_v3 stem only) or "pixelwise+ban" (both)
    stem: str = "patch"
    match: str = "none"
    # box: "center" (the centre head's size and offset towers, OSTrack's), "ban" (NanoTrack v3's pretrained box
    # branch on the stem maps gives the size and offset maps; nanotrack_v3 stem only) or "center+ban" (both, fused
    # by agreement: each cell takes the branch's box where the two sizes agree and the centre head's where they
    # differ, the branch's weight exp(-(r / box_agreement)^2) for r the larger |log| ratio of their sides; see
    # MambaTrack._fuse_boxes). The score map is the centre head's in each.
    box: str = "center"
    box_agreement: float = 0.3
    # visual encoder (Vim-S: 384 x 24, bimamba v2, outputs averaged)
    embed_dim: int = 384
    depth: int = 24
    d_state: int = 16
    expand: int = 2
    d_conv: int = 4
    drop_path: float = 0.0
    # language branch (mamba-130m; GPT-NeoX-20B BPE, vocab 50277 padded to 50280)
    lm_d_model: int = 768
    lm_layers: int = 24
    lm_vocab: int = 50280
    lm_d_state: int = 16
    freeze_language: bool = True
    tokenizer: str = "gpt-neox-20b"
    tokenizer_path: str = ""
    max_prompt_tokens: int = 64
    # cross-modal mamba
    cmm_expand: int = 2
    cmm_d_state: int = 16
    # center head (OSTrack: 256 channels)
    head_channels: int = 256
    # low-light enhancer (Retinexformer/RetinexMamba: n_feat 40, num_blocks [1, 2, 2], d_state 16 doubling)
    mlle_n_feat: int = 40
    mlle_num_blocks: tuple[int, int, int] = (1, 2, 2)
    mlle_d_state: int = 16
    mlle_expand: int = 2
    mlle_ffn_mult: int = 4
    # 1: enhance at full crop resolution (the paper); s > 1: estimate on the crop downscaled s times and
    # apply the upsampled light-up map and residual at full resolution (see model/mlle.py)
    mlle_scale: int = 1

    def __post_init__(self) -> None:
        for name in ("template_size", "search_size"):
            size = getattr(self, name)
            if size % self.stride:
                raise ValueError(f"ModelConfig.{name}={size} is not a multiple of stride={self.stride}")
        if len(self.mlle_num_blocks) != 3 or min(self.mlle_num_blocks) < 0:
            raise ValueError(f"ModelConfig.mlle_num_blocks={self.mlle_num_blocks!r} needs 3 counts >= 0 "
                             "(full resolution, half resolution, bottleneck)")
        if self.mlle_n_feat % 4:
            raise ValueError(f"ModelConfig.mlle_n_feat={self.mlle_n_feat} must be a multiple of 4 "
                             "(the estimator's 5x5 conv has 4 groups)")
        if self.stem not in STEMS:
            raise ValueError(f"ModelConfig.stem={self.stem!r}: use one of {', '.join(STEMS)}")
        if self.stem == "nanotrack_v3" and (self.stride, self.embed_dim) != (16, 96):
            raise ValueError(f"ModelConfig: the nanotrack_v3 stem gives 96 channels at stride 16, got "
                             f"embed_dim={self.embed_dim}, stride={self.stride}")
        if self.match not in MATCHES:
            raise ValueError(f"ModelConfig.match={self.match!r}: use one of {', '.join(MATCHES)}")
        if self.box not in BOXES:
            raise ValueError(f"ModelConfig.box={self.box!r}: use one of {', '.join(BOXES)}")
        if not self.box_agreement > 0:
            raise ValueError(f"ModelConfig.box_agreement={self.box_agreement!r} must be > 0 (a log size ratio)")
        for field_, reads_ban in (("match", "ban" in self.match_aids), ("box", "ban" in self.box_parts)):
            if reads_ban and self.stem != "nanotrack_v3":
                raise ValueError(f"ModelConfig.{field_}={getattr(self, field_)!r} reads NanoTrack v3's head, which "
                                 f"needs the nanotrack_v3 stem, not {self.stem!r}")
            if reads_ban and self.template_size // self.stride != 8:
                raise ValueError(f"ModelConfig.{field_}={getattr(self, field_)!r}: NanoTrack v3's head correlates "
                                 f"an 8x8 template map, got template_size={self.template_size} at stride {self.stride}")
        if not isinstance(self.mlle_scale, int) or isinstance(self.mlle_scale, bool) or self.mlle_scale < 1:
            raise ValueError(f"ModelConfig.mlle_scale={self.mlle_scale!r} must be an integer >= 1 "
                             "(1: full resolution)")
        if self.tokenizer not in ("gpt-neox-20b", "byte"):
            raise ValueError(f"ModelConfig.tokenizer={self.tokenizer!r}: use 'gpt-neox-20b' or 'byte'")

    @property
    def feat_size(self) -> int:
        """Side of the search feature map the head predicts on (256 / 16 = 16)."""
        return self.search_size // self.stride

    @property
    def match_aids(self) -> tuple[str, ...]:
        """The matching aids ``match`` names: ``()``, ``("pixelwise",)``, ``("ban",)`` or both."""
        return tuple(aid for aid in self.match.split("+") if aid != "none")

    @property
    def box_parts(self) -> tuple[str, ...]:
        """The parts ``box`` names: ``("center",)``, ``("ban",)`` or both."""
        return tuple(self.box.split("+"))

    @property
    def num_template_tokens(self) -> int:
        return (self.template_size // self.stride) ** 2

    @property
    def num_search_tokens(self) -> int:
        return self.feat_size ** 2

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["mlle_num_blocks"] = list(self.mlle_num_blocks)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ModelConfig":
        """Inverse of `to_dict`; unknown keys are an error (a config from a newer, different model)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"ModelConfig: unknown keys {unknown}")
        values = dict(data)
        if "mlle_num_blocks" in values:
            values["mlle_num_blocks"] = tuple(int(v) for v in values["mlle_num_blocks"])
        return cls(**values)

    def replace(self, **changes: Any) -> "ModelConfig":
        return dataclasses.replace(self, **changes)


PAPER = ModelConfig()

# Same structure, sized for real time on 2 CPU cores. The visual stem is NanoTrack v3's tracking-trained
# MobileNetV3 (96 channels at stride 16: template 8x8, search 16x16 tokens, as Vim-S's patches), because
# an encoder learned from the few real sequences reachable here does not generalise (AUC 0.05 on real video);
# pixel-wise matching hands the Vim layers the template-search similarity from the first step. The
# byte-level tokenizer keeps the language embedding tiny (264 x 128); no pretrained language model exists at
# this size, so the language encoder is trained. The enhancer keeps the estimator and the restorer U-Net,
# with 4 base channels and its one IFSSM block in the bottleneck only (num_blocks (0, 0, 1)): an IFSSM block
# costs memory traffic of many small ops at high resolution, more than FLOPs.
# mlle_scale 4 runs that enhancer on a 64 x 64 copy of the search crop and applies its light-up map and
# residual at 256 x 256: 5 ms against 22 ms at full resolution (benchmarks/bench_mlle.py).
TINY = ModelConfig(
    preset="tiny",
    stem="nanotrack_v3",
    match="pixelwise+ban",
    embed_dim=96,
    depth=4,
    d_state=8,
    lm_d_model=128,
    lm_layers=2,
    lm_vocab=264,
    lm_d_state=8,
    freeze_language=False,
    tokenizer="byte",
    cmm_d_state=8,
    head_channels=64,
    mlle_n_feat=4,
    mlle_num_blocks=(0, 0, 1),
    mlle_d_state=4,
    mlle_expand=1,
    mlle_ffn_mult=2,
    mlle_scale=4,
)

PRESETS: dict[str, ModelConfig] = {"paper": PAPER, "tiny": TINY}


def get_preset(name: str) -> ModelConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown model preset {name!r}; choose one of {sorted(PRESETS)}") from None
