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
    stage_ms: dict[str, float]
    """Mean milliseconds per worker stage (mailbox wait, decode, track, outputs, publish) in the window."""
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
        self._stage_sums: dict[str, float] = {}
        self._since = time.monotonic()
        self._window = [0, 0, 0, 0]  # received, processed, rejected, errors
        self._totals = [0, 0, 0, 0]
        self.last_error = ""
        self._last_error_at = -float("inf")

    def _add(self, index: int) -> None:
        with self._lock:
            self._window[index] += 1
            self._totals[index] += 1

    def received(self) -> None:
        self._add(0)

    def processed(self, latency_ms: float | None, stages_ms: dict[str, float]) -> None:
        """One frame done; ``latency_ms`` None when it has none (stamped after the clock's now: a clock jump)."""
        with self._lock:
            if latency_ms is not None:
                self._latencies.append(latency_ms)
            for name, value in stages_ms.items():
                self._stage_sums[name] = self._stage_sums.get(name, 0.0) + value
        self._add(1)

    def clear_latencies(self) -> None:
        """Forget the window's latencies (the clock they were measured against has jumped)."""
        with self._lock:
            self._latencies.clear()

    def rejected(self) -> None:
        self._add(2)

    def error(self, text: str) -> None:
        self.last_error = text
        self._last_error_at = time.monotonic()
        self._add(3)

    def seconds_since_error(self) -> float:
        return time.monotonic() - self._last_error_at

    def snapshot(self) -> StatsWindow:
        """The window since the last call (rates come from a steady clock; latencies are ROS-time based)."""
        with self._lock:
            now = time.monotonic()
            received, processed, rejected, errors = self._window
            stages = {name: total / processed for name, total in self._stage_sums.items()} if processed else {}
            window = StatsWindow(now - self._since, received, processed, tuple(self._latencies), stages, rejected,
                                 errors, *self._totals)
            self._since, self._window = now, [0, 0, 0, 0]
            self._latencies.clear()
            self._stage_sums = {}
            return window
