"""Per-frame latency of ``Tracker.update`` on real frames, per preset, enhancer off and on.

    .venv/bin/python benchmarks/bench_tracker.py [--presets tiny paper] [--frames 30] [--device cpu]

Uses the committed weights of a preset when present, else random weights of the same architecture (the
latency does not depend on the weight values; the table says which). Frames come from
``../shared/data/tracking/<sequence>`` (the script exits with a message when it is absent); the tracker is
started on the sequence's first ground-truth box. Threads as the commands set them (`--threads`, 0 = default).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

from mambatrack_ros.runtime_threads import add_threads_argument, apply_threads, prepare_environment

prepare_environment()  # before torch is imported, as the commands do
import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from mambatrack_ros.model.checkpoint import load_checkpoint
from mambatrack_ros.model.mambatrack import build_model
from mambatrack_ros.model.presets import get_preset
from mambatrack_ros.tracking import Tracker, TrackerConfig

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tracking"
WEIGHTS = Path(__file__).resolve().parents[1] / "mambatrack_ros" / "weights"
STAGES = ("crop", "enhance", "network", "post")


def load_frames(sequence: Path, count: int) -> tuple[list[np.ndarray], tuple[float, ...]]:
    """The first ``count`` frames as RGB arrays (decoded before timing) and the first ground-truth box."""
    paths = sorted((sequence / "img").iterdir())[:count]
    frames = [cv2.cvtColor(cv2.imread(str(p), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for p in paths]
    first = (sequence / "groundtruth_rect.txt").read_text().splitlines()[0]
    box = tuple(float(v) for v in first.replace("\t", ",").split(",")[:4])
    return frames, box


def load_model(preset: str, device: str) -> tuple[torch.nn.Module, str]:
    if (WEIGHTS / f"{preset}.pt").is_file():
        return load_checkpoint(preset, device=device), "trained"
    torch.manual_seed(0)
    return build_model(get_preset(preset)), "random"


def run(tracker: Tracker, frames: list[np.ndarray], box: tuple[float, ...], warmup: int) -> list[dict]:
    tracker.initialize(frames[0], box)
    for frame in frames[1:1 + warmup]:
        tracker.update(frame)
    return [tracker.update(frame).timings_ms for frame in frames[1 + warmup:]]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    parser.add_argument("--frames", type=int, default=30, help="timed frames per run (paper: a third)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--sequence", default="uav123_10fps_boat1")
    parser.add_argument("--device", default="auto")
    add_threads_argument(parser)
    args = parser.parse_args()
    sequence = DATA / args.sequence
    if not sequence.is_dir():
        print(f"skipped: no frames at {sequence}")
        return 0
    threads = apply_threads(args.threads)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"sequence {args.sequence}, torch {torch.__version__}, {threads} threads, "
          f"load average {load} (on a shared machine the figures scale with it)\n")
    print("| preset | weights | device | enhancer | frames | mean ms | median ms | p90 ms | fps | "
          + " | ".join(f"{s} ms" for s in STAGES) + " |")
    print("|" + "---|" * (9 + len(STAGES)))
    for preset in args.presets:
        count = args.frames if preset != "paper" else max(3, args.frames // 3)
        frames, box = load_frames(sequence, 1 + args.warmup + count)
        model, weights = load_model(preset, "cpu")
        for mode in ("never", "always"):
            tracker = Tracker(TrackerConfig(device=args.device, enhance_mode=mode), model=model)
            timings = run(tracker, frames, box, args.warmup)
            totals = sorted(t["total"] for t in timings)
            p90 = totals[min(len(totals) - 1, int(0.9 * len(totals)))]
            mean = statistics.fmean(totals)
            stages = " | ".join(f"{statistics.fmean(t[s] for t in timings):.1f}" for s in STAGES)
            print(f"| {preset} | {weights} | {tracker.device} | {'on' if mode == 'always' else 'off'} | "
                  f"{len(totals)} | {mean:.1f} | {statistics.median(totals):.1f} | {p90:.1f} | "
                  f"{1e3 / mean:.1f} | {stages} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
