"""A CPU hog beside a measurement: one busy core, as a robot's other work (or a training job) would make it."""
from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def cpu_hog(enabled: bool = True) -> Iterator[None]:
    """While inside, a ``while True: pass`` child process keeps one core busy (nothing when not enabled)."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if enabled else None
    try:
        yield
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()
