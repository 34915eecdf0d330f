"""Throughput of the bag side: synthetic night-flight rendering, bag writing and reading (mcap, sqlite3),
and synchronous replay through the tracking pipeline.

    .venv/bin/python benchmarks/bench_replay.py [--frames 100] [--replay-frames 20] [--device cpu] [--threads N]

Replay uses the committed tiny weights when present, else random weights of the same architecture (speed
does not depend on the values; the table says which), with the enhancer off and in auto mode, on the threads
`mambatrack-replay` uses (`--threads`, default one; OpenMP's passive wait). The load average is printed: on a
shared machine figures scale with it.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from mambatrack_ros.runtime_threads import add_threads_argument, apply_threads, prepare_environment

prepare_environment()  # before torch is imported, as mambatrack-replay does
import torch  # noqa: E402

from mambatrack_ros.bag import topics as T  # noqa: E402
from mambatrack_ros.bag.io import BagReader  # noqa: E402
from mambatrack_ros.bag.replay import replay  # noqa: E402
from mambatrack_ros.bag.tracking_bag import write_tracking_bag  # noqa: E402
from mambatrack_ros.model.checkpoint import resolve_checkpoint, save_checkpoint  # noqa: E402
from mambatrack_ros.model.mambatrack import build_model  # noqa: E402
from mambatrack_ros.model.presets import get_preset  # noqa: E402
from mambatrack_ros.synthetic.night_flight import NightFlightConfig, NightFlightScene  # noqa: E402
from mambatrack_ros.tracking import TrackerConfig  # noqa: E402


def checkpoint(tmp: Path) -> tuple[str, str]:
    if resolve_checkpoint("tiny").is_file():
        return "tiny", "trained"
    torch.manual_seed(0)
    return str(save_checkpoint(tmp / "tiny_random.pt", build_model(get_preset("tiny")))), "random"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=100, help="frames rendered and written")
    p.add_argument("--replay-frames", type=int, default=20)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--device", default="cpu")
    add_threads_argument(p)
    args = p.parse_args()
    threads = apply_threads(args.threads)
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; torch {torch.__version__}, "
          f"{threads} thread(s)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        config = NightFlightConfig(width=args.width, height=args.height, num_frames=args.frames)
        t = time.perf_counter()
        scene = NightFlightScene(config, seed=0)
        frames = [scene.render(i) for i in range(len(scene))]
        dt = time.perf_counter() - t
        rows.append((f"render night flight {args.width}x{args.height}", f"{args.frames / dt:.1f} frames/s",
                     f"{dt:.2f} s for {args.frames}"))
        mb = sum(f.nbytes for f in frames) / 1e6
        for storage in ("mcap", "sqlite3"):
            bag = tmp / storage
            t = time.perf_counter()
            write_tracking_bag(bag, frames, config.fps, prompt=scene.prompt, groundtruth=scene.boxes, storage=storage)
            dt = time.perf_counter() - t
            rows.append((f"write {storage} (raw rgb8)", f"{args.frames / dt:.0f} frames/s", f"{mb / dt:.0f} MB/s"))
            t = time.perf_counter()
            with BagReader(bag) as r:
                n = sum(1 for m in r.messages([T.IMAGE]) if r.decode(m))
            dt = time.perf_counter() - t
            rows.append((f"read + decode {storage}", f"{n / dt:.0f} frames/s", f"{mb / dt:.0f} MB/s"))
        ckpt, kind = checkpoint(tmp)
        for mode in ("never", "auto"):
            summary = replay(tmp / "mcap", None, TrackerConfig(checkpoint=ckpt, device=args.device, enhance_mode=mode),
                             max_frames=args.replay_frames, progress=False)
            lat = summary.latency()
            rows.append((f"replay tiny ({kind} weights), enhancer {mode}", f"{summary.rate_hz:.1f} frames/s",
                         f"per frame mean {lat['mean_ms']:.0f} ms, p95 {lat['p95_ms']:.0f} ms, "
                         f"enhancer on {summary.enhanced}/{summary.frames}"))
    print("\n| step | rate | detail |\n|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
