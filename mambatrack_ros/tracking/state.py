"""The lost-target rule: N consecutive low scores mean lost, one good score means found again."""
from __future__ import annotations

import enum


class TrackState(enum.StrEnum):
    """What the tracker is doing; a ``str`` so it prints, logs and compares as ``"tracking"`` etc."""

    IDLE = "idle"
    TRACKING = "tracking"
    LOST = "lost"
    REDETECTING = "redetecting"
    """Lost, and searching the whole frame for the target (``redetect_windows`` > 0)."""
    # The contract (docs/ARCHITECTURE.md) spells the members in lower case; both spellings work.
    idle = "idle"
    tracking = "tracking"
    lost = "lost"
    redetecting = "redetecting"

    @property
    def is_lost(self) -> bool:
        """Lost, whether or not the whole frame is being searched."""
        return self in (TrackState.LOST, TrackState.REDETECTING)


class LostMonitor:
    """Counts consecutive frames with a score under the threshold and derives the state from the count.

    The Prometheus rule (``siam_rpn.py``: lost after N low frames) with thresholds as parameters; recovery
    needs one frame at or above the threshold. With ``score_relative`` r > 0 the threshold is also at least r
    times the track's own confident score (a running mean of the scores of its found frames): targets score at
    different levels, so a fixed threshold either declares a loss late for a target that scores high or falsely
    for one that scores low, while a fall against the track's own level means the same on both.
    """

    REFERENCE_RATE = 0.1
    """Weight of each found frame's score in the running reference (a memory of about 10 frames)."""

    def __init__(self, score_threshold: float, lost_frames: int, redetect: bool = False,
                 score_relative: float = 0.0) -> None:
        self.score_threshold = score_threshold
        self.lost_frames = lost_frames
        self.redetect = redetect
        """Report the lost state as ``redetecting``: the tracker searches the whole frame meanwhile."""
        self.score_relative = score_relative
        self.state = TrackState.IDLE
        self.low_score_frames = 0
        self.reference: float | None = None
        """The running mean of the found frames' scores since ``start``; None before the first."""

    @property
    def threshold(self) -> float:
        """The score the next frame must reach to count as found."""
        if self.score_relative <= 0.0 or self.reference is None:
            return self.score_threshold
        return max(self.score_threshold, self.score_relative * self.reference)

    def set_redetect(self, redetect: bool) -> None:
        """Switch re-detection on or off; a lost track is renamed at once."""
        self.redetect = redetect
        if self.state.is_lost:
            self.state = TrackState.REDETECTING if redetect else TrackState.LOST

    def start(self) -> None:
        self.state = TrackState.TRACKING
        self.low_score_frames = 0
        self.reference = None

    def stop(self) -> None:
        self.state = TrackState.IDLE
        self.low_score_frames = 0
        self.reference = None

    def observe(self, score: float) -> TrackState:
        """Feed one frame's score; returns the new state."""
        if self.state is TrackState.IDLE:
            raise RuntimeError("LostMonitor.observe called before start()")
        if score >= self.threshold:
            self.low_score_frames = 0
            self.state = TrackState.TRACKING
            rate = self.REFERENCE_RATE
            self.reference = score if self.reference is None else (1.0 - rate) * self.reference + rate * score
        else:
            self.low_score_frames += 1
            if self.low_score_frames >= self.lost_frames:
                self.state = TrackState.REDETECTING if self.redetect else TrackState.LOST
        return self.state
