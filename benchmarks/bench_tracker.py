"""Per-frame latency of ``Tracker.update`` on real frames, per preset, enhancer off and on; then the peers.

    .venv/bin/python benchmarks/bench_tracker.py [--presets tiny paper] [--peers nano nano3] [--frames 30] \
        [--device cpu] [--mlle-scale S] [--runtimes torch onnxruntime] [--threads N] [--hog]

Uses the committed weights of a preset when present, else random weights of the same architecture (the
latency does not depend on the weight values; the table says which). `--mlle-scale` runs the enhancer at
that `mlle_scale` instead of the checkpoint's own (same weights). `--runtimes` says what runs the stem and
head on the CPU (`TrackerConfig.runtime`; the tracker's default is onnxruntime when installed). Frames come from
``../shared/data/tracking/<sequence>`` (the script exits with a message when it is absent); the tracker is
started on the sequence's first ground-truth box. Threads as the commands set them (`--threads`, 0 = default).
The peers are the evaluation's NanoTrack v2 (``nano``: ``cv2.TrackerNano``) and v3 (``nano3``: onnxruntime),
timed through the same ``update`` that ``mambatrack-eval`` calls (RGB frame in, box out), with OpenCV and
onnxruntime on the same thread count; a peer whose files or packages are missing is reported as skipped.
``--hog`` runs it all beside a ``while True: pass`` process (one busy core, as a robot's other work).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

from hog import cpu_hog

from mambatrack_ros.runtime_threads import add_threads_argument, apply_threads, prepare_environment

prepare_environment()  # before torch is imported, as the commands do
import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from mambatrack_ros.evaluation.trackers import build_tracker, check_available, parse_tracker_spec  # noqa: E402
from mambatrack_ros.model.checkpoint import load_checkpoint  # noqa: E402
from mambatrack_ros.model.mambatrack import build_model, with_mlle_scale  # noqa: E402
from mambatrack_ros.model.onnx_parts import use_onnxruntime  # noqa: E402
from mambatrack_ros.model.presets import get_preset  # noqa: E402
from mambatrack_ros.tracking import Tracker, TrackerConfig  # noqa: E402
from mambatrack_ros.tracking.tracker import resolve_device  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tracking"
WEIGHTS = Path(__file__).resolve().parents[1] / "mambatrack_ros" / "weights"
PEER_DIRS = {"nano": DATA.parent / "models" / "nanotrack_v2", "nano3": DATA.parent / "models" / "nanotrack_v3"}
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


def peer_update_ms(kind: str, frames: list[np.ndarray], box: tuple[float, ...], warmup: int,
                   threads: int) -> tuple[str, list[float]]:
    """(tracker name, ms per ``update``) of an evaluation peer, after ``warmup`` untimed frames."""
    spec = parse_tracker_spec(f"{kind}:{PEER_DIRS[kind]}")
    check_available(spec)
    tracker = build_tracker(spec, threads=threads)
    tracker.initialize(frames[0], box, "")
    for frame in frames[1:1 + warmup]:
        tracker.update(frame)
    times = []
    for frame in frames[1 + warmup:]:
        start = time.perf_counter()
        tracker.update(frame)
        times.append((time.perf_counter() - start) * 1e3)
    return spec.name, times


def summary(times_ms: list[float]) -> tuple[float, float, float]:
    """Mean, median and 90th percentile."""
    ordered = sorted(times_ms)
    p90 = ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))]
    return statistics.fmean(ordered), statistics.median(ordered), p90


def print_presets(args: argparse.Namespace, sequence: Path) -> None:
    print("| preset | weights | device | runtime | mlle_scale | enhancer | frames | mean ms | median ms | p90 ms | "
          "fps | " + " | ".join(f"{s} ms" for s in STAGES) + " |")
    print("|" + "---|" * (11 + len(STAGES)))
    for preset, runtime in ((p, r) for p in args.presets for r in args.runtimes):
        count = args.frames if preset != "paper" else max(3, args.frames // 3)
        frames, box = load_frames(sequence, 1 + args.warmup + count)
        model, weights = load_model(preset, "cpu")
        if args.mlle_scale:
            model = with_mlle_scale(model, args.mlle_scale)
        model = model.to(resolve_device(args.device)).eval()
        runs_on = "onnxruntime" if use_onnxruntime(model, runtime) else "torch"
        for mode in ("never", "always"):
            tracker = Tracker(TrackerConfig(device=args.device, enhance_mode=mode), model=model)
            timings = run(tracker, frames, box, args.warmup)
            mean, median, p90 = summary([t["total"] for t in timings])
            stages = " | ".join(f"{statistics.fmean(t[s] for t in timings):.1f}" for s in STAGES)
            print(f"| {preset} | {weights} | {tracker.device} | {runs_on} | {model.config.mlle_scale} | "
                  f"{'on' if mode == 'always' else 'off'} | "
                  f"{len(timings)} | {mean:.1f} | {median:.1f} | {p90:.1f} | "
                  f"{1e3 / mean:.1f} | {stages} |", flush=True)


def print_peers(args: argparse.Namespace, sequence: Path, threads: int) -> None:
    frames, box = load_frames(sequence, 1 + args.warmup + args.frames)
    height, width = frames[0].shape[:2]
    print("| peer | frame | frames | mean ms | median ms | p90 ms | fps |\n|---|---|---|---|---|---|---|")
    for kind in args.peers:
        try:
            name, times = peer_update_ms(kind, frames, box, args.warmup, threads)
        except (FileNotFoundError, RuntimeError) as exc:
            print(f"| {kind} | skipped: {exc} | | | | | |")
            continue
        mean, median, p90 = summary(times)
        print(f"| {name} | {width}x{height} | {len(times)} | {mean:.1f} | {median:.1f} | {p90:.1f} | "
              f"{1e3 / mean:.1f} |", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="*", default=["tiny", "paper"])
    parser.add_argument("--peers", nargs="*", default=list(PEER_DIRS), choices=list(PEER_DIRS))
    parser.add_argument("--frames", type=int, default=30, help="timed frames per run (paper: a third)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--sequence", default="uav123_10fps_boat1")
    parser.add_argument("--device", default="auto")
    add_threads_argument(parser)
    parser.add_argument("--mlle-scale", type=int, default=0, help="enhancer mlle_scale (0: the checkpoint's)")
    parser.add_argument("--runtimes", nargs="*", default=["torch", "onnxruntime"], choices=["torch", "onnxruntime"],
                        help="what runs the network around its scans on the CPU, one table row pair each")
    parser.add_argument("--hog", action="store_true", help="everything beside a CPU hog (one busy core)")
    args = parser.parse_args()
    sequence = DATA / args.sequence
    if not sequence.is_dir():
        print(f"skipped: no frames at {sequence}")
        return 0
    threads = apply_threads(args.threads)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"sequence {args.sequence}, torch {torch.__version__}, {threads} threads, "
          f"{'one core held by a CPU hog, ' if args.hog else ''}"
          f"load average {load} (on a shared machine the figures scale with it)\n")
    with cpu_hog(args.hog):
        if args.presets:
            print_presets(args, sequence)
        if args.presets and args.peers:
            print()
        if args.peers:
            print_peers(args, sequence, threads)
    return 0


if __name__ == "__main__":
    sys.exit(main())
