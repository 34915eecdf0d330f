"""Reading weight files and copying them into modules with every mismatch named.

Shared by our own checkpoints and the public ones (Vim-S, mamba-130m), so all of them fail the same way:
a `CheckpointError` that names the file and lists the keys that are missing, unexpected or mis-shaped.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable

import torch
from torch import Tensor, nn


class CheckpointError(RuntimeError):
    """A weight file that cannot be used; the message names the file and what is wrong."""


def read_file(path: str | Path) -> Any:
    """torch.load on CPU with weights_only (no code runs from the file)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: file not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a corrupt or foreign file
        raise CheckpointError(f"{path}: not a PyTorch checkpoint ({type(exc).__name__}: {exc})") from exc


def state_dict_from(obj: Any, path: str | Path, keys: Iterable[str] = ("model", "state_dict")) -> dict[str, Tensor]:
    """The tensor dict inside a loaded file: under one of `keys`, or the file itself."""
    if isinstance(obj, dict):
        for key in keys:
            if isinstance(obj.get(key), dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not all(isinstance(v, Tensor) for v in obj.values()):
        raise CheckpointError(f"{path}: no state dict of tensors found (looked under {list(keys)})")
    return obj


def _list(items: list[str], limit: int = 12) -> str:
    shown = ", ".join(items[:limit])
    return shown + (f", ... ({len(items) - limit} more)" if len(items) > limit else "")


def load_into(module: nn.Module, state: dict[str, Tensor], path: str | Path, what: str,
              allow_missing: Iterable[str] = ()) -> None:
    """Copy `state` into `module` strictly: every module key present with the same shape, nothing extra.

    `allow_missing`: keys the file need not provide (e.g. parameters that have no pretrained counterpart).
    """
    own = module.state_dict()
    allowed = set(allow_missing)
    missing = sorted(k for k in own if k not in state and k not in allowed)
    unexpected = sorted(k for k in state if k not in own)
    mismatched = sorted(f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                        for k in state if k in own and state[k].shape != own[k].shape)
    problems = []
    if mismatched:
        problems.append(f"shape mismatch [{_list(mismatched)}]")
    if missing:
        problems.append(f"missing keys [{_list(missing)}]")
    if unexpected:
        problems.append(f"unexpected keys [{_list(unexpected)}]")
    if problems:
        raise CheckpointError(f"{path}: cannot load {what}: " + "; ".join(problems))
    with torch.no_grad():
        for key, value in state.items():
            own[key].copy_(value.to(own[key].dtype))
