"""``Tracker.update`` per-frame time against the thread settings, with and without a CPU hog beside it.

    .venv/bin/python benchmarks/bench_threads.py [--frames 20] [--threads torch 1 2 0] [--policies unset PASSIVE]

Each setting runs in a fresh process (OpenMP reads OMP_WAIT_POLICY when torch is imported): ``torch`` leaves
torch's own default (one thread per core), a number is given to `apply_threads` (0 = the package's default).
The hog is one ``while True: pass`` process, as a robot's other work would be; the enhancer is on (night).
Frames come from ``../shared/data/tracking/<sequence>``; without them the script says so and exits.
On a shared machine the figures scale with its load, printed beside them.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from hog import cpu_hog

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tracking"


def child(frames: int, threads: str, sequence: str, warmup: int = 3) -> None:
    """One measurement, printed as JSON: per-frame totals (ms) of the timed frames."""
    import torch  # here, after the parent chose the environment

    from mambatrack_ros.datasets.sequences import load_sequence
    from mambatrack_ros.runtime_threads import apply_threads
    from mambatrack_ros.tracking import Tracker, TrackerConfig

    if threads != "torch":
        apply_threads(int(threads))
    seq = load_sequence(DATA / sequence)
    rgb = [seq.read_frame(i) for i in range(1 + warmup + frames)]
    tracker = Tracker(TrackerConfig(device="cpu", enhance_mode="always"))
    tracker.initialize(rgb[0], tuple(float(v) for v in seq.gt[0]))
    totals = [tracker.update(frame).timings_ms["total"] for frame in rgb[1:]][warmup:]
    print(json.dumps({"threads": torch.get_num_threads(), "ms": totals}))


def measure(frames: int, threads: str, policy: str, sequence: str) -> dict:
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    env.pop("OMP_NUM_THREADS", None)
    if policy != "unset":
        env["OMP_WAIT_POLICY"] = policy
    out = subprocess.run([sys.executable, __file__, "--child", threads, "--frames", str(frames),
                          "--sequence", sequence], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--threads", nargs="+", default=["torch", "1", "2", "0"])
    parser.add_argument("--policies", nargs="+", default=["unset", "PASSIVE"])
    parser.add_argument("--sequence", default="uav123_10fps_boat1")
    parser.add_argument("--no-hog", action="store_true", help="only the runs without the hog")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.frames, args.child, args.sequence)
        return 0
    if not (DATA / args.sequence).is_dir():
        print(f"skipped: no frames at {DATA / args.sequence}")
        return 0
    print(f"tiny preset, enhancer on, {args.frames} timed frames of {args.sequence}, "
          f"{len(os.sched_getaffinity(0))} CPUs\n")
    print("| hog | threads asked | torch threads | OMP_WAIT_POLICY | mean ms | median ms | p90 ms | fps | load avg |")
    print("|---|---|---|---|---|---|---|---|---|")
    for hog in ([False] if args.no_hog else [False, True]):
        with cpu_hog(hog):
            for threads in args.threads:
                for policy in args.policies:
                    got = measure(args.frames, threads, policy, args.sequence)
                    ms = sorted(got["ms"])
                    mean = statistics.fmean(ms)
                    p90 = ms[min(len(ms) - 1, int(0.9 * len(ms)))]
                    asked = {"torch": "torch default", "0": "0 (package default)"}.get(threads, threads)
                    print(f"| {'yes' if hog else 'no'} | {asked} | {got['threads']} | {policy} | {mean:.1f} | "
                          f"{statistics.median(ms):.1f} | {p90:.1f} | {1e3 / mean:.1f} | "
                          f"{os.getloadavg()[0]:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
