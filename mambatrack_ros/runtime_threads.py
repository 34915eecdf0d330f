"""How many threads the tracker's processes use for torch, OpenMP and OpenCV, set on purpose.

Why: torch's default is one intra-op thread per core whose idle threads spin-wait. Each op ends on a barrier
that waits for every thread, so when another process keeps one of two cores busy a frame took seconds
(benchmarks/bench_threads.py: 2.4 s against ~0.05-0.1 s with OMP_WAIT_POLICY=PASSIVE, so that idle OpenMP
threads sleep). PASSIVE only works when set before torch is imported: the commands call `prepare_environment`
first thing (`mambatrack_ros.entry`, the node's main). With it in place the default is every CPU this process
may run on: on two cores beside a busy core, replay and the node ran 1.4-2.6x faster on two threads than on
one. Without it (a library user who did not set it) the default is one thread, which cannot collapse. The
inter-op pool is not used by inference and stays at one thread.
"""
from __future__ import annotations

import argparse
import logging
import os

from mambatrack_ros.runtime_memory import keep_freed_memory

log = logging.getLogger(__name__)

WAIT_POLICY_ENV = "OMP_WAIT_POLICY"


def default_threads() -> int:
    """Every CPU this process may run on (its affinity, not the machine's count) when idle OpenMP threads
    sleep (OMP_WAIT_POLICY=PASSIVE), else 1: spinning threads collapse beside a busy core.
    """
    if os.environ.get(WAIT_POLICY_ENV, "").strip().upper() == "PASSIVE":
        return len(os.sched_getaffinity(0))
    return 1


def add_threads_argument(parser: argparse.ArgumentParser) -> None:
    """The ``--threads`` option every tracking command has (the node's ``threads`` parameter)."""
    parser.add_argument("--threads", type=int, default=0,
                        help="torch intra-op and OpenCV threads; 0 (default) = every CPU this process may use, "
                             "or 1 when OMP_WAIT_POLICY is not PASSIVE")


def prepare_environment() -> None:
    """Before torch is imported: no OpenMP spin-wait, unless the user chose a policy; and freed frame buffers
    kept for the next frame (`runtime_memory.keep_freed_memory`), the other per-process setting of the commands.
    """
    os.environ.setdefault(WAIT_POLICY_ENV, "PASSIVE")
    keep_freed_memory()


def apply_threads(threads: int = 0) -> int:
    """Set torch intra-op (and MKL / OpenMP), torch inter-op and OpenCV threads; 0 = `default_threads()`.

    Returns the intra-op count in use. Call it before the first torch op, from any thread: torch applies the
    count to threads that start their first parallel op later (the node's worker thread).
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
        raise ValueError(f"threads must be an integer >= 0 (0 = default), got {threads!r}")
    import cv2
    import torch

    count = threads or default_threads()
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
