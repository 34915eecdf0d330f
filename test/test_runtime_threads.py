"""Thread settings: what `apply_threads` sets, and that the OpenMP wait policy is in place before torch loads.

Each case runs in a fresh interpreter: torch's inter-op pool and OpenMP's environment are per process.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from mambatrack_ros.runtime_threads import DEFAULT_THREADS, apply_threads


def _run(code: str, **env: str) -> dict:
    full = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**full, **env})
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


PROBE = """
import json, os
from mambatrack_ros.runtime_threads import apply_threads, prepare_environment
prepare_environment()
import cv2, torch
used = apply_threads({threads})
print(json.dumps(dict(used=used, torch=torch.get_num_threads(), interop=torch.get_num_interop_threads(),
                      cv2=cv2.getNumThreads(), policy=os.environ.get("OMP_WAIT_POLICY"))))
"""


@pytest.mark.parametrize("threads", [0, 1, 2])
def test_apply_threads_sets_torch_interop_and_opencv(threads):
    got = _run(PROBE.format(threads=threads))
    want = threads or DEFAULT_THREADS
    assert got["used"] == got["torch"] == got["cv2"] == want and got["interop"] == 1
    assert got["policy"] == "PASSIVE"


def test_a_wait_policy_the_user_chose_is_kept():
    got = _run(PROBE.format(threads=2), OMP_WAIT_POLICY="ACTIVE")
    assert got["policy"] == "ACTIVE" and got["used"] == got["torch"] == 2


@pytest.mark.parametrize("bad", [-1, 1.5, True, "2"])
def test_bad_thread_counts_are_refused_with_the_value(bad):
    with pytest.raises(ValueError, match="threads must be an integer >= 0"):
        apply_threads(bad)


def test_freed_frame_buffers_stay_in_the_process():
    """glibc takes the thresholds (a frame's buffers then come from the heap, not from fresh mappings)."""
    import platform

    from mambatrack_ros.runtime_memory import keep_freed_memory

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("mallopt is glibc's")
    assert keep_freed_memory() is True
