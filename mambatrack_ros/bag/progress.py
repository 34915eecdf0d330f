"""A plain progress bar on stderr (no dependency): redrawn in place on a terminal, a line per 10 % in logs."""
from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    def __init__(self, total: int, label: str = "frames", stream: TextIO | None = None,
                 enabled: bool = True) -> None:
        self.total, self.label, self.done = max(int(total), 0), label, 0
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._start = time.monotonic()
        self._last_draw = 0.0
        self._last_decile = -1

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled:
            return
        now = time.monotonic()
        if self._tty:
            if now - self._last_draw >= 0.1 or self.done >= self.total:
                self._last_draw = now
                self.stream.write("\r" + self._line(now))
                self.stream.flush()
        elif self.total:
            decile = min(10, self.done * 10 // self.total)
            if decile > self._last_decile:
                self._last_decile = decile
                self.stream.write(self._line(now) + "\n")
                self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._tty:
            self.stream.write("\r" + self._line(time.monotonic()) + "\n")
            self.stream.flush()

    def _line(self, now: float) -> str:
        elapsed = max(now - self._start, 1e-9)
        rate = self.done / elapsed
        if self.total:
            filled = min(30, self.done * 30 // self.total)
            bar = "#" * filled + "-" * (30 - filled)
            eta = (self.total - self.done) / rate if rate > 0 else 0.0
            return f"[{bar}] {self.done}/{self.total} {self.label} {rate:.1f}/s eta {eta:.0f}s"
        return f"{self.done} {self.label} {rate:.1f}/s"
