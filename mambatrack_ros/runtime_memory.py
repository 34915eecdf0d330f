"""Keep freed frame buffers in the process instead of handing them back to the kernel after every frame.

Why: glibc serves an allocation above its mmap threshold (128 KiB at first) with a fresh mapping and unmaps it
on free. A 1280x720 rgb8 frame is 2.7 MB, so every frame's buffers were new pages, and their first touch paid a
page fault per 4 KiB page: inside `mambatrack-replay` the search crop took 6.7 ms on a frame's first touch
against 0.8 ms on the same frame right after (docs/measurements.md). With the heap serving those buffers and
keeping what is freed, the replay's crop stage went from 8.3 to 3.0 ms a frame. The cost is resident memory:
up to `TRIM_BYTES` of freed heap stays mapped.
"""
from __future__ import annotations

import ctypes
import logging
import sys

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_BYTES = 32 * 1024 * 1024  # glibc's largest mmap threshold on 64-bit: a 4K rgb8 frame (25 MB) fits under it
TRIM_BYTES = 256 * 1024 * 1024


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process; False (and nothing changed) off glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # musl and other C libraries have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    done = mallopt(M_MMAP_THRESHOLD, MMAP_BYTES) == 1 and mallopt(M_TRIM_THRESHOLD, TRIM_BYTES) == 1
    if not done:
        log.info("glibc refused the malloc thresholds; frames' buffers are mapped afresh each frame")
    return done
