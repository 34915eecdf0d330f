"""Enhanced-crop PSNR / SSIM of a checkpoint's MLLE per `mlle_scale`, on the model card's held-out pairs.

    .venv/bin/python benchmarks/mlle_quality.py [--checkpoint tiny] [--scales 1 2 4] [--pairs 24]

The pairs are those `mambatrack-train enhancer` validates on: the last 20 % of the frames of
``../shared/data/tracking/uav123_10fps_{boat1,wakeboard7}``, darkened, 256x256, seed 12345 (the script
exits with a message when the frames are absent). Also prints the same figures for gamma correction and
the darkened input, which do not depend on the scale.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from mambatrack_ros.model.checkpoint import load_checkpoint
from mambatrack_ros.model.mambatrack import with_mlle_scale
from mambatrack_ros.training.data_spec import DataSpec, split_day_frames
from mambatrack_ros.training.enhancer_stage import EnhancerData, enhance_uint8, held_out_pairs, image_scores

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tracking"
SEQUENCES = ("uav123_10fps_boat1", "uav123_10fps_wakeboard7")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="tiny")
    parser.add_argument("--scales", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--pairs", type=int, default=24)
    args = parser.parse_args()
    if not all((DATA / s).is_dir() for s in SEQUENCES):
        print(f"skipped: no frames at {DATA}/{{{','.join(SEQUENCES)}}}")
        return 0
    held_out = [f for s in SEQUENCES for f in split_day_frames(DataSpec("day", str(DATA / s), 1.0))[1]]
    pairs = held_out_pairs(EnhancerData(held_out, []), args.pairs)
    base = load_checkpoint(args.checkpoint)
    print(f"checkpoint {args.checkpoint}, {len(pairs)} held-out 256x256 pairs\n")
    print("| mlle_scale | PSNR dB | SSIM | gamma PSNR dB | input PSNR dB |")
    print("|---|---|---|---|---|")
    for scale in args.scales:
        model = with_mlle_scale(base, scale)
        s = image_scores(pairs, lambda ims: enhance_uint8(model, ims, torch.device("cpu")))
        print(f"| {scale} | {s['psnr_enhancer']:.2f} | {s['ssim_enhancer']:.3f} | {s['psnr_gamma']:.2f} | "
              f"{s['psnr_input']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
