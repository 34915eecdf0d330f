"""Our checkpoint format: the weights together with the config (and so the tokenizer) they belong to.

File = torch.save({"format": FORMAT, "version": __version__, "preset": name, "config": config.to_dict(),
"model": state_dict, "storage_dtype": "float32" | "float16", **extra}). fp16 storage halves the file
(the default tiny checkpoint must stay small); weights are always loaded back as fp32.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Optional

import torch
from torch import nn

from .. import __version__
from .language import load_mamba_lm_weights
from .mambatrack import MambaTrack, build_model
from .presets import ModelConfig
from .vim import load_vim_weights
from .weights_io import CheckpointError, load_into, read_file

__all__ = ["FORMAT", "CheckpointError", "save_checkpoint", "load_checkpoint", "load_matching", "resolve_checkpoint",
           "load_vim_weights", "load_mamba_lm_weights"]

log = logging.getLogger(__name__)

FORMAT = "mambatrack_ros.checkpoint/1"
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
_RESERVED = {"format", "version", "preset", "config", "model", "storage_dtype"}


def _shipped_name(text: str) -> bool:
    """Whether ``text`` names shipped weights ("tiny") rather than a file."""
    return bool(text) and "/" not in text and "\\" not in text and not text.endswith((".pt", ".pth"))


def resolve_checkpoint(name_or_path: str | Path) -> Path:
    """A bare name ("tiny") means mambatrack_ros/weights/<name>.pt; anything else is a path."""
    text = str(name_or_path)
    return WEIGHTS_DIR / f"{text}.pt" if _shipped_name(text) else Path(text).expanduser()


def save_checkpoint(path: str | Path, model: MambaTrack, extra: Optional[dict[str, Any]] = None,
                    half: bool = False) -> Path:
    """Write `model` (and `extra`, e.g. epoch or metrics) to `path`; `half` stores floats as fp16."""
    extra = dict(extra or {})
    clash = sorted(_RESERVED & set(extra))
    if clash:
        raise ValueError(f"save_checkpoint: extra keys {clash} are reserved")
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu().clone()
             for k, v in model.state_dict().items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "version": __version__, "preset": model.config.preset,
               "config": model.config.to_dict(), "model": state,
               "storage_dtype": "float16" if half else "float32", **extra}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(name_or_path: str | Path, expect_preset: Optional[str] = None) -> dict[str, Any]:
    """The checked payload of one of our checkpoint files (format, preset and config validated)."""
    path = resolve_checkpoint(name_or_path)
    if _shipped_name(str(name_or_path)) and not path.is_file():
        shipped = ", ".join(sorted(p.stem for p in WEIGHTS_DIR.glob("*.pt"))) or "none"
        raise CheckpointError(f"no shipped weights named {name_or_path!r} (shipped: {shipped}; a preset without "
                              "them, such as paper, needs your own trained checkpoint's .pt path)")
    payload = read_file(path)
    if not isinstance(payload, dict) or "format" not in payload:
        raise CheckpointError(f"{path}: not a mambatrack_ros checkpoint (no 'format' key); for public Vim or "
                              "mamba weights use load_vim_weights / load_mamba_lm_weights")
    if payload["format"] != FORMAT:
        raise CheckpointError(f"{path}: format {payload['format']!r}, this version reads {FORMAT!r}")
    for key in ("preset", "config", "model"):
        if key not in payload:
            raise CheckpointError(f"{path}: checkpoint has no {key!r} entry")
    if expect_preset is not None and payload["preset"] != expect_preset:
        raise CheckpointError(f"{path}: checkpoint is preset {payload['preset']!r}, expected {expect_preset!r}")
    if payload.get("version") != __version__:
        log.info("%s was written by mambatrack_ros %s (this is %s)", path, payload.get("version"), __version__)
    return payload


def load_checkpoint(name_or_path: str | Path, device: str | torch.device = "cpu",
                    expect_preset: Optional[str] = None) -> MambaTrack:
    """Rebuild the model from the stored config, load its weights, move it to `device`, eval mode."""
    path = resolve_checkpoint(name_or_path)
    payload = read_checkpoint(path, expect_preset)
    try:
        config = ModelConfig.from_dict(payload["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad config: {exc}") from exc
    model = build_model(config)
    load_into(model, _renamed(payload), path, f"{config.preset} model")
    model = model.to(device).eval()
    log.info("loaded %s checkpoint %s", config.preset, path)
    return model


def _renamed(payload: dict[str, Any]) -> dict[str, Any]:
    """Files written before the stem seam (no ``stem`` in their config) call the patch stem ``patch_embed``."""
    state = payload["model"]
    if "stem" in payload["config"]:
        return state
    return {k.replace("backbone.patch_embed.", "backbone.stem.", 1): v for k, v in state.items()}


def load_matching(model: MambaTrack, name_or_path: str | Path) -> list[str]:
    """Warm start: copy every tensor of the checkpoint whose name and shape match ``model``.

    For a model whose preset changed (a new stem, a wider head): the parts that still fit are kept.
    Returns the model's keys that were not filled (logged with the file's keys left unused).
    """
    path = resolve_checkpoint(name_or_path)
    state = _renamed(read_checkpoint(path))
    own = model.state_dict()
    fits = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    unfilled = sorted(set(own) - set(fits))
    load_into(model, fits, path, f"fitting tensors into the {model.config.preset} model", allow_missing=unfilled)
    unused = sorted(set(state) - set(fits))
    log.info("warm start from %s: %d tensors copied; %d of the model not in the file (e.g. %s); %d of the file "
             "not used (e.g. %s)", path, len(fits), len(unfilled), unfilled[:3], len(unused), unused[:3])
    return unfilled


def count_parameters(module: nn.Module) -> tuple[int, int]:
    """(learnable, total) parameter counts."""
    params = list(module.parameters())
    return sum(p.numel() for p in params if p.requires_grad), sum(p.numel() for p in params)
