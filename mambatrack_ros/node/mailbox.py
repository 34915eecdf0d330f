"""The hand-over between the executor and the worker thread: one slot per kind of input, newest wins.

A frame that is overwritten before the worker takes it is counted as dropped, so latency never grows
with load and memory stays at one frame. Commands get one slot each as well; a reset cancels a ROI that
was posted before it, so the worker sees the same order the node received.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class Work:
    reset: bool
    prompt: str | None
    roi: Box | None
    frame: Any | None
    """Whatever the producer posted (the node posts ``(image_msg, received_ns)``)."""


class Mailbox:
    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: Any | None = None
        self._prompt: str | None = None
        self._roi: Box | None = None
        self._reset = False
        self._closed = False
        self.dropped = 0

    def post_frame(self, frame: Any) -> bool:
        """Put the newest frame in the slot; True when it replaced one the worker never saw."""
        with self._cond:
            replaced = self._frame is not None
            if replaced:
                self.dropped += 1
            self._frame = frame
            self._cond.notify()
            return replaced

    def post_prompt(self, prompt: str) -> None:
        with self._cond:
            self._prompt = prompt
            self._cond.notify()

    def post_roi(self, roi: Box) -> None:
        with self._cond:
            self._roi = roi
            self._cond.notify()

    def post_reset(self) -> None:
        with self._cond:
            self._reset, self._roi = True, None
            self._cond.notify()

    def take(self, timeout: float | None = None) -> Work | None:
        """Everything posted since the last take, waiting for something; None once closed or on timeout."""
        with self._cond:
            if not self._cond.wait_for(self._pending, timeout) or self._closed:
                return None
            work = Work(self._reset, self._prompt, self._roi, self._frame)
            self._reset, self._prompt, self._roi, self._frame = False, None, None, None
            return work

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def _pending(self) -> bool:
        return self._closed or self._reset or self._frame is not None or self._prompt is not None \
            or self._roi is not None
