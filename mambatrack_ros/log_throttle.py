"""Repeated warnings paced, so that a flood of one bad input (30 a second from a camera) does not bury the console."""
from __future__ import annotations

import threading
import time


class LogThrottle:
    """First occurrence of a message at once, then at most one per ``period`` s with a count of the rest.

    Keyed by the text, so two different bad inputs each get their first warning (per-call-site throttling
    would hide the second). Wall time is fine here: this paces the console, it stamps nothing.
    """

    def __init__(self, period: float = 5.0, max_keys: int = 256) -> None:
        self._period, self._max_keys = period, max_keys
        self._seen: dict[str, list[float | int]] = {}
        self._lock = threading.Lock()

    def check(self, key: str) -> int | None:
        """None to stay quiet, else the number of repeats suppressed since the last time it was shown."""
        now = time.monotonic()
        with self._lock:
            entry = self._seen.get(key)
            if entry is None:
                if len(self._seen) >= self._max_keys:
                    self._seen.pop(next(iter(self._seen)))
                self._seen[key] = [now, 0]
                return 0
            if now - entry[0] >= self._period:
                suppressed, entry[0], entry[1] = entry[1], now, 0
                return int(suppressed)
            entry[1] += 1
            return None

    def line(self, text: str, key: str | None = None) -> str | None:
        """``text`` to log now, with the count of repeats held back, or None to stay quiet; ``key`` (default: the
        text) names what counts as a repeat when the text carries a changing number.
        """
        suppressed = self.check(text if key is None else key)
        if suppressed is None:
            return None
        return text + (f" (repeated {suppressed} more times)" if suppressed else "")
