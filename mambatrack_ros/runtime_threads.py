"""How many threads the tracker's processes use for torch, OpenMP and OpenCV, set on purpose.

Why one by default: the tracker's network is many small ops (a 64x64 enhancer pass, five scans over 320
tokens), and a second intra-op thread is woken and joined at every one of them. On this project's 2-core
machine that costs more than it gives: `Tracker.update` with the enhancer on took 18-26 ms a frame on one
thread against 31-39 ms on two, idle, and 19-26 against 23-29 ms beside a busy core (one thread faster in 7
of 8 runs); `mambatrack-replay` of a 720p bag ran at 40-48 frames/s against 28-37
(benchmarks/bench_threads.py, bench_replay_720p.py; docs/measurements.md). One thread also leaves the other
cores to the camera driver and the ROS executor.

More threads (``--threads N``, the node's ``threads``) need idle OpenMP threads to sleep, not spin: spinning
threads collapse beside a busy core (a frame took 2.4 s with torch's defaults). So the commands set
OMP_WAIT_POLICY=PASSIVE before torch is imported (`prepare_environment`, from `mambatrack_ros.entry` and the
node's main), unless the user chose a policy. The inter-op pool is not used by inference and stays at one thread.
"""
from __future__ import annotations

import argparse
import logging
import os

from mambatrack_ros.runtime_memory import keep_freed_memory

log = logging.getLogger(__name__)

WAIT_POLICY_ENV = "OMP_WAIT_POLICY"


DEFAULT_THREADS = 1
"""What ``threads=0`` means: one intra-op thread (the module docstring says why)."""


def add_threads_argument(parser: argparse.ArgumentParser) -> None:
    """The ``--threads`` option every tracking command has (the node's ``threads`` parameter)."""
    parser.add_argument("--threads", type=int, default=0,
                        help="torch intra-op, onnxruntime and OpenCV threads; 0 (default) = 1: the tracker's ops are "
                             "small, and on 2 cores one thread ran 1.2-1.5x faster than two")


def prepare_environment() -> None:
    """Before torch is imported: no OpenMP spin-wait, unless the user chose a policy; and freed frame buffers
    kept for the next frame (`runtime_memory.keep_freed_memory`), the other per-process setting of the commands.
    """
    os.environ.setdefault(WAIT_POLICY_ENV, "PASSIVE")
    keep_freed_memory()


def apply_threads(threads: int = 0) -> int:
    """Set torch intra-op (and MKL / OpenMP), torch inter-op and OpenCV threads; 0 = `DEFAULT_THREADS`.

    Returns the intra-op count in use. Call it before the first torch op, from any thread: torch applies the
    count to threads that start their first parallel op later (the node's worker thread).
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
        raise ValueError(f"threads must be an integer >= 0 (0 = default), got {threads!r}")
    import cv2
    import torch

    count = threads or DEFAULT_THREADS
    torch.set_num_threads(count)
    if torch.get_num_interop_threads() != 1:
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:  # the inter-op pool already started (a second call in one process): harmless
            pass
    cv2.setNumThreads(count)
    log.info("threads: torch intra-op %d, inter-op %d, OpenCV %d, %s=%s", count, torch.get_num_interop_threads(),
             cv2.getNumThreads(), WAIT_POLICY_ENV, os.environ.get(WAIT_POLICY_ENV, "(library default)"))
    return count
