"""`mambatrack-info`: parameters per module and GFLOPs per tracked frame of a preset.

Dense ops are counted with torch.utils.flop_counter (2 FLOPs per multiply-add) on the "meta" device,
so nothing is computed; each selective scan is counted analytically at SCAN_FLOPS_PER_UPDATE per state
update (exp(dt*A), dt*B*u, the state FMA and the C read-out).
"""
from __future__ import annotations

import argparse
import logging
from typing import Optional

import torch
from torch.utils.flop_counter import FlopCounterMode

from .checkpoint import count_parameters
from .mamba import scan_shapes_only
from .mambatrack import MambaTrack, build_model
from .presets import PRESETS, get_preset

SCAN_FLOPS_PER_UPDATE = 9
PAPER_PARAMS_M = (15.9, 150.5)  # learnable / total, MambaTrack paper Table (speed & memory)
MODULES = (("mlle", "MLLE enhancer"), ("backbone", "visual encoder (Vim)"), ("language", "language branch"),
           ("cmm", "cross-modal mamba"), ("head", "center head"))


def count_flops(model: MambaTrack, fn_name: str, *args: object) -> tuple[float, float]:
    """(dense GFLOPs, scan GFLOPs) of one call of `model.<fn_name>(*args)`."""
    with torch.no_grad(), scan_shapes_only() as shapes, FlopCounterMode(display=False) as counter:
        getattr(model, fn_name)(*args)
    scan = sum(b * d * length * n for b, d, length, n in shapes) * SCAN_FLOPS_PER_UPDATE
    return counter.get_total_flops() / 1e9, scan / 1e9


def frame_flops(model: MambaTrack, prompt: str = "a white car at night") -> dict[str, tuple[float, float]]:
    """GFLOPs (dense, scan) of each per-frame step and of the once-per-prompt language encoding."""
    cfg = model.config
    device = next(model.parameters()).device
    template = torch.rand(1, 3, cfg.template_size, cfg.template_size, device=device)
    search = torch.rand(1, 3, cfg.search_size, cfg.search_size, device=device)
    text = torch.zeros(1, cfg.embed_dim, device=device)
    ids, lengths = model.tokenize([prompt], device)
    return {
        "tracking (encoder + CMM + head)": count_flops(model, "forward", template, search, text),
        "MLLE on the search crop": count_flops(model, "enhance", search),
        "MLLE on the template (once)": count_flops(model, "enhance", template),
        "language prompt (once per prompt)": count_flops(model, "encode_text", ids, lengths),
    }


def report(preset: str) -> str:
    config = get_preset(preset)
    logging.getLogger("mambatrack_ros.model.tokenizer").setLevel(logging.ERROR)
    with torch.device("meta"):
        model = build_model(config).eval()
    lines = [f"MambaTrack preset {preset!r}", "", f"{'module':<28} {'learnable':>12} {'total':>12}"]
    for attr, label in MODULES:
        learn, total = count_parameters(getattr(model, attr))
        lines.append(f"{label:<28} {learn / 1e6:>11.2f}M {total / 1e6:>11.2f}M")
    learn, total = count_parameters(model)
    lines.append(f"{'all':<28} {learn / 1e6:>11.2f}M {total / 1e6:>11.2f}M")
    lines.append(f"{'paper (Table: MambaTrack)':<28} {PAPER_PARAMS_M[0]:>11.1f}M {PAPER_PARAMS_M[1]:>11.1f}M")
    lines += ["", f"{'GFLOPs':<36} {'dense':>8} {'scans':>8} {'total':>8}"]
    flops = frame_flops(model)
    for name, (dense, scan) in flops.items():
        lines.append(f"{name:<36} {dense:>8.2f} {scan:>8.2f} {dense + scan:>8.2f}")
    per_frame = sum(flops["tracking (encoder + CMM + head)"])
    enhanced = per_frame + sum(flops["MLLE on the search crop"])
    lines += ["", f"per tracked frame: {per_frame:.2f} GFLOPs without enhancement, "
                  f"{enhanced:.2f} GFLOPs with MLLE on the search crop"]
    return "\n".join(lines)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="mambatrack-info", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    args = parser.parse_args(argv)
    print(report(args.preset))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
