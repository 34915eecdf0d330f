"""Node start to ready: ``python -m mambatrack_ros.node`` with its defaults, timed to its ``mambatrack ready`` line.

    .venv/bin/python benchmarks/bench_start.py [--starts 3] [--cold] [--hog]

Each start is a new process on the CPU (the shipped weights, onnxruntime where installed), loopback DDS in a
domain of its own. ``--cold`` gives each start an empty ONNX graph cache (``MAMBATRACK_CACHE_DIR``), as the
first start on a new machine; without it the cache is warmed by one untimed start first. ``--hog`` holds one
core busy beside the starts. The issue on real time asks for at most 5 s.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from mambatrack_ros.ros_env import local_dds_environment

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))
local_dds_environment()

from hog import cpu_hog  # noqa: E402
from ros_helpers import NodeProcess  # noqa: E402


def start_seconds(log_dir: Path, cache: Path, index: int) -> float:
    env = {**os.environ, "MAMBATRACK_CACHE_DIR": str(cache)}
    t0 = time.monotonic()
    with NodeProcess(["-m", "mambatrack_ros.node", "--ros-args", "-p", "device:=cpu"],
                     log_dir / f"start_{index}.log", env=env) as node:
        node.wait_for_log(r"mambatrack ready", timeout=300)
        return time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--starts", type=int, default=3, help="timed starts (default 3)")
    p.add_argument("--cold", action="store_true", help="an empty ONNX graph cache for every start")
    p.add_argument("--hog", action="store_true", help="one core held busy beside the starts")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp, cpu_hog(args.hog):
        root = Path(tmp)
        print(f"{'cold' if args.cold else 'warm'} cache, {'one core busy' if args.hog else 'no hog'}, "
              f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}", flush=True)
        if not args.cold:
            start_seconds(root, root / "cache", -1)
        times = []
        for i in range(args.starts):
            times.append(start_seconds(root, root / (f"cache{i}" if args.cold else "cache"), i))
            print(f"start {i + 1}: {times[-1]:.1f} s", flush=True)
    print(f"start to ready: median {statistics.median(times):.1f} s, max {max(times):.1f} s (target 5 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
