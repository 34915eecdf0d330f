"""``mambatrack-replay`` on a real 1280x720 sequence made into a bag: frames/s and where each frame's time goes.

    .venv/bin/python benchmarks/bench_replay_720p.py [--frames 80] [--threads 0 1 2] [--hog] [--no-images]

The sequence (``../shared/data/tracking/uav123_10fps_boat1``, darkened with seed 3 so the enhancer runs, as
at night) is converted once into a temporary bag; each run replays it with the committed tiny weights and
writes an output bag, as the command does. Rows: frames/s including bag read and write, then the mean
milliseconds per frame of each stage (read, decode, crop, enhance, network, post, outputs, write).
``--hog`` repeats every run with a ``while True: pass`` process beside it. Without the data the script says
so and exits. The load average is printed: on a shared machine the figures scale with it.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from hog import cpu_hog

from mambatrack_ros.runtime_threads import apply_threads, prepare_environment

prepare_environment()  # before torch is imported, as mambatrack-replay does
from mambatrack_ros.bag.convert import convert_folder  # noqa: E402
from mambatrack_ros.bag.replay import STAGES, replay  # noqa: E402
from mambatrack_ros.tracking.options import OPTIONS, TrackerConfig  # noqa: E402
from mambatrack_ros.types import ENHANCE_MODES  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tracking"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sequence", default="uav123_10fps_boat1")
    p.add_argument("--frames", type=int, default=80)
    p.add_argument("--threads", type=int, nargs="+", default=[0])
    p.add_argument("--enhance-mode", default=OPTIONS["enhance_mode"].default, choices=ENHANCE_MODES)
    p.add_argument("--storage", default="mcap", choices=("mcap", "sqlite3"))
    p.add_argument("--hog", action="store_true", help="also run each setting beside a CPU hog")
    p.add_argument("--no-images", action="store_true", help="as mambatrack-replay --no-images")
    args = p.parse_args()
    folder = DATA / args.sequence
    if not folder.is_dir():
        print(f"skipped: no frames at {folder}")
        return 0
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        bag = tmp / "in"
        convert_folder(folder, bag, max_frames=args.frames, darken_seed=3)
        copied = "without" if args.no_images else "with"
        print(f"{args.sequence} (darkened), {args.frames} frames, {args.storage} output {copied} the input images, "
              f"enhancer {args.enhance_mode}, "
              f"{len(os.sched_getaffinity(0))} CPUs, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}\n")
        print("| hog | threads | frames/s | " + " | ".join(f"{s} ms" for s in STAGES) + " | load avg |")
        print("|---|---|---|" + "---|" * len(STAGES) + "---|")
        for hog in ([False, True] if args.hog else [False]):
            with cpu_hog(hog):
                for i, threads in enumerate(args.threads):
                    used = apply_threads(threads)
                    config = TrackerConfig(device="cpu", enhance_mode=args.enhance_mode)
                    summary = replay(bag, tmp / f"out_{hog}_{i}", config, storage=args.storage, progress=False,
                                     copy_images=not args.no_images)
                    stages = " | ".join(f"{v:.1f}" for v in summary.stage_means().values())
                    print(f"| {'yes' if hog else 'no'} | {used} | {summary.rate_hz:.1f} | {stages} | "
                          f"{os.getloadavg()[0]:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
