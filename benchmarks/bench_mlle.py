"""Per-block CPU time of the low-light enhancer (MLLE) of a checkpoint, per crop size, thread count and
`mlle_scale` (1: full resolution; s > 1: estimated on the crop downscaled s times, applied at full size).

    .venv/bin/python benchmarks/bench_mlle.py [--checkpoint tiny] [--sizes 256 128] [--threads 1 2] \
        [--scales 1 2 4] [--repeats 30]

Each block's time is the mean wall time between forward hooks around it (nested blocks are included in
their parent's row); `total` is the whole `model.enhance` call timed without hooks. The input is a dark
random crop (the time does not depend on the pixel values).
"""
from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict

import torch
from torch import nn

from mambatrack_ros.model.checkpoint import load_checkpoint
from mambatrack_ros.model.mambatrack import MambaTrack, with_mlle_scale


def profiled_blocks(mlle: nn.Module) -> list[tuple[str, nn.Module]]:
    """The whole MLLE (""), the estimator and its convs, the restorer's stages (each encoder / decoder
    level's convs and IFSSM), and the IFA / SS2D / FFN of each IFSSM block. Containers never run forward,
    so they get no row.
    """
    out = []
    for name, module in mlle.named_modules():
        parts = name.split(".") if name else []
        level = len(parts) == 4 and parts[1] in ("encoder_layers", "decoder_layers")
        block_part = len(parts) >= 3 and parts[-3] == "blocks" and parts[-2].isdigit() and parts[-1].isdigit()
        if len(parts) <= 2 or level or block_part:
            out.append((name, module))
    return out


def time_blocks(model: MambaTrack, x: torch.Tensor, repeats: int) -> dict[str, float]:
    """Mean ms per call of every profiled block, over `repeats` enhance calls."""
    totals: dict[str, float] = defaultdict(float)
    starts: dict[str, float] = {}
    handles = []
    for name, module in profiled_blocks(model.mlle):
        handles.append(module.register_forward_pre_hook(
            lambda _m, _a, n=name: starts.__setitem__(n, time.perf_counter())))
        handles.append(module.register_forward_hook(
            lambda _m, _a, _o, n=name: totals.__setitem__(n, totals[n] + time.perf_counter() - starts[n])))
    try:
        with torch.no_grad():
            for _ in range(repeats):
                model.enhance(x)
    finally:
        for h in handles:
            h.remove()
    return {n: 1000 * t / repeats for n, t in totals.items()}


def time_total(model: MambaTrack, x: torch.Tensor, repeats: int) -> float:
    with torch.no_grad():
        for _ in range(3):
            model.enhance(x)
        start = time.perf_counter()
        for _ in range(repeats):
            model.enhance(x)
    return 1000 * (time.perf_counter() - start) / repeats


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="tiny")
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 128])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--scales", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    base = load_checkpoint(args.checkpoint)
    models = {s: with_mlle_scale(base, s) for s in args.scales}
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"checkpoint {args.checkpoint}, torch {torch.__version__}, load average {load} "
          "(on a shared machine the figures scale with it)\n")
    columns = [(size, threads, scale) for size in args.sizes for threads in args.threads for scale in args.scales]
    rows: dict[str, list[str]] = defaultdict(lambda: [""] * len(columns))
    totals = []
    for i, (size, threads, scale) in enumerate(columns):
        torch.set_num_threads(threads)
        x = torch.rand(1, 3, size, size, generator=torch.Generator().manual_seed(0)) * 0.2
        totals.append(f"{time_total(models[scale], x, args.repeats):.2f}")
        for name, ms in time_blocks(models[scale], x, args.repeats).items():
            rows[name][i] = f"{ms:.2f}"
    print("| block (ms) | " + " | ".join(f"{s}px {t}t s={k}" for s, t, k in columns) + " |")
    print("|---|" + "---|" * len(columns))
    for name, cells in rows.items():
        print(f"| {name or 'mlle (with hooks)'} | " + " | ".join(cells) + " |")
    print("| **total (no hooks)** | " + " | ".join(f"**{t}**" for t in totals) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
