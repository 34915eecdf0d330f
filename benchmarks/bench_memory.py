"""The tracker's resident memory through the life of a track, with and without ``Tracker.warm_up``.

    .venv/bin/python benchmarks/bench_memory.py [--rounds 3] [--no-warm-up]

One process per run (RSS is a process's figure): the committed ``tiny`` weights on the CPU, the soak's
camera (1280x720, the textured frames with a moving square), all frames made before the first reading.
Each round tracks 60 frames, then loses the target on 30 black frames (the lost search and the
re-detection windows, enhancer on), then changes the prompt. It prints RSS after the start and every 10
frames, and the step of the first loss: what the node's soak (soak_node.py) sees as growth when its
baseline comes before the first loss; and the ms of the first round's first lost frames with windows. With the
warm-up the start pays for every batch size a track uses.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mambatrack_ros.runtime_threads import add_threads_argument, apply_threads, prepare_environment

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))  # the soak's camera frames

PROMPTS = ("yellow box", "bright square", "the target")


def rss_mib() -> float:
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3, help="track, lose, change prompt: this many times")
    p.add_argument("--no-warm-up", action="store_true", help="start without Tracker.warm_up (as before)")
    add_threads_argument(p)
    args = p.parse_args(argv)
    prepare_environment()  # as the node and replay run: passive OpenMP wait, freed buffers kept (torch comes next)
    import numpy as np
    from ros_helpers import moving_square, moving_square_box

    from mambatrack_ros.tracking import Tracker, TrackerConfig

    frames = [moving_square(i, 720, 1280) for i in range(10)]
    black = np.ones((720, 1280, 3), np.uint8)  # near black; np.ones writes its pages now, np.zeros would not
    apply_threads(args.threads)
    tracker = Tracker(TrackerConfig(checkpoint="tiny", device="cpu"))
    tracker.set_prompt(PROMPTS[0])
    if not args.no_warm_up:
        tracker.warm_up()
    start = rss_mib()
    print(f"warm-up {'off' if args.no_warm_up else 'on'}: RSS {start:.1f} MiB after the start")
    before_loss = after_loss = 0.0
    first_lost_ms: list[float] = []
    for round_ in range(args.rounds):
        tracker.initialize(frames[0], moving_square_box(0, 720, 1280))
        tracked, lost = [], []
        for i in range(60):
            tracker.update(frames[i % 10])
            if i % 10 == 9:
                tracked.append(rss_mib())
        for i in range(30):
            result = tracker.update(black)
            if round_ == 0 and len(result.searched) > 1:
                first_lost_ms.append(result.timings_ms["total"])
            if i % 10 == 9:
                lost.append(rss_mib())
        if round_ == 0:
            before_loss, after_loss = tracked[-1], lost[-1]
        print(f"round {round_ + 1} ({tracker.prompt!r}): tracked " + " ".join(f"{v:.0f}" for v in tracked)
              + " | lost " + " ".join(f"{v:.0f}" for v in lost) + f" MiB ({tracker.state})")
        tracker.set_prompt(PROMPTS[(round_ + 1) % len(PROMPTS)])
    print(f"first loss: {before_loss:.1f} -> {after_loss:.1f} MiB ({100 * (after_loss / before_loss - 1):+.1f} %); "
          f"end {rss_mib():.1f} MiB; load average {os.getloadavg()[0]:.1f}")
    print("the first lost frames with windows, ms: " + " ".join(f"{v:.0f}" for v in first_lost_ms[:8]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
