"""The hand-over between the executor and the worker thread: one slot per kind of input, newest wins.

A frame that is overwritten before the worker takes it is counted as dropped, so latency never grows
with load and memory stays at one frame. Commands get one slot each as well; a reset cancels a ROI that
was posted before it, so the worker sees the same order the node received.

The one exception to newest-wins: the first frame after a ROI is the frame the ROI was drawn for
("start on the next frame"), so it is kept until the worker takes it, and newer frames queue behind it in
the ordinary slot. Without that, a busy worker would start the track on a later frame with the old box.
A frame still waiting when a ROI arrives predates it and is dropped.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

from mambatrack_ros.types import Box


@dataclass(frozen=True)
class Work:
    reset: bool
    prompt: str | None
    roi: Box | None
    frame: Any | None
    """Whatever the producer posted: the node posts ``(raw CDR bytes, the msg_adapters.cdr reader that views
    them, time.perf_counter() at arrival)``, so only frames the worker takes are ever read."""


class Mailbox:
    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: Any | None = None
        self._prompt: str | None = None
        self._roi: Box | None = None
        self._start_frame: Any | None = None
        self._start_pending = False  # a ROI arrived and its start frame has not yet
        self._reset = False
        self._closed = False
        self.dropped = 0

    def post_frame(self, frame: Any) -> bool:
        """Put the newest frame in the slot; True when it replaced one the worker never saw."""
        with self._cond:
            if self._start_pending:
                self._start_frame, self._start_pending = frame, False
                self._cond.notify()
                return False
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
            for waiting in (self._frame, self._start_frame):
                self.dropped += waiting is not None
            self._roi, self._frame, self._start_frame, self._start_pending = roi, None, None, True
            self._cond.notify()

    def post_reset(self) -> None:
        with self._cond:
            if self._start_frame is not None:  # its ROI is cancelled: an ordinary frame again, newest wins
                if self._frame is None:
                    self._frame = self._start_frame
                else:
                    self.dropped += 1
            self._reset, self._roi, self._start_frame, self._start_pending = True, None, None, False
            self._cond.notify()

    def take(self, timeout: float | None = None) -> Work | None:
        """Everything posted since the last take, waiting for something; None once closed or on timeout."""
        with self._cond:
            if not self._cond.wait_for(self._pending, timeout) or self._closed:
                return None
            if self._start_frame is not None:  # the ROI's start frame first; a newer frame waits for the next take
                frame, self._start_frame = self._start_frame, None
            else:
                frame, self._frame = self._frame, None
            work = Work(self._reset, self._prompt, self._roi, frame)
            self._reset, self._prompt, self._roi = False, None, None
            return work

    def close(self) -> None:
        """Make ``take`` return None (the worker stops); commands posted meanwhile wait for ``reopen``."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def reopen(self) -> None:
        """Accept work again after ``close``; frames from before are stale and dropped, commands kept."""
        with self._cond:
            for waiting in (self._frame, self._start_frame):
                self.dropped += waiting is not None
            self._frame = self._start_frame = None
            self._closed = False

    def _pending(self) -> bool:
        return self._closed or self._reset or self._frame is not None or self._start_frame is not None \
            or self._prompt is not None or self._roi is not None
