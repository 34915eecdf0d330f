"""Counters and a latency window for /diagnostics, written by both threads (one lock)."""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class StatsWindow:
    """What happened since the previous snapshot, plus running totals."""

    seconds: float
    received: int
    processed: int
    latencies_ms: tuple[float, ...]
    rejected: int
    errors: int
    total_received: int
    total_processed: int
    total_rejected: int
    total_errors: int


class NodeStats:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latencies: deque[float] = deque(maxlen=2000)
        self._since = time.monotonic()
        self._window = [0, 0, 0, 0]  # received, processed, rejected, errors
        self._totals = [0, 0, 0, 0]
        self.last_error = ""

    def _add(self, index: int) -> None:
        with self._lock:
            self._window[index] += 1
            self._totals[index] += 1

    def received(self) -> None:
        self._add(0)

    def processed(self, latency_ms: float) -> None:
        with self._lock:
            self._latencies.append(latency_ms)
        self._add(1)

    def rejected(self) -> None:
        self._add(2)

    def error(self, text: str) -> None:
        self.last_error = text
        self._add(3)

    def snapshot(self) -> StatsWindow:
        """The window since the last call (rates come from a steady clock; latencies are ROS-time based)."""
        with self._lock:
            now = time.monotonic()
            received, processed, rejected, errors = self._window
            window = StatsWindow(now - self._since, received, processed, tuple(self._latencies), rejected, errors,
                                 *self._totals)
            self._since, self._window = now, [0, 0, 0, 0]
            self._latencies.clear()
            return window
