"""Global re-detection while the target is lost: the frame tiled in search windows, a few searched per frame.

The lost search (``lost_search_factor`` around the last confident box) never finds a target that comes back
elsewhere in the frame. Long-term trackers (LTMU, SiamRPN++-LT) search the whole frame instead; on a CPU
that costs one network pass per window, so here the windows are searched round-robin, a fixed budget per
frame, nearest to where the target was lost first, batched with the lost search around the last confident
box; once the whole frame has been searched, optionally only on every ``redetect_interval``-th frame (a
long loss then takes less of the live rate; recovery is slower, docs/redetection.md). A crop budget caps the
network passes of a lost frame: with a budget of 1 the frames alternate between the lost search and a window, so
a lost frame costs what a tracked one does and a live camera's rate holds while re-detecting. The best of a
frame's crops becomes a candidate when its score passes the threshold; the track resumes only after the
candidate scores again on the next frame(s), searched as a normal tracking crop around it, so a look-alike
seen once does not take the track.
"""
from __future__ import annotations

import math

import numpy as np

from mambatrack_ros.tracking.crops import resized
from mambatrack_ros.types import Box

OVERLAP = 1.0 / 3.0
"""Share of a window's side its neighbours overlap: a point between neighbouring centres lies at least 1/6
side inside one of them, so a target (1/6 of the side at the default 6x) lies whole in at least one window;
the outermost windows reach the frame's border."""
SCALE_LIMIT = 2.0
"""The windows' target size stays within this factor of the size the track started at: a box that grew while
the tracker drifted onto background would otherwise make the windows too coarse to see the target in."""
_MASK_STEP = 8  # pixels per cell of the coverage mask


def lost_batch(windows: int, crops: int) -> int:
    """The most crops one lost frame puts through the network: the lost search and ``windows`` windows, within
    a ``crops`` budget (0: none).
    """
    return 1 + windows if not crops else min(crops, 1 + windows)


def limit_scale(box: Box, reference: Box, limit: float = SCALE_LIMIT) -> Box:
    """``box`` about its centre, scaled so its side ``sqrt(w * h)`` is within ``limit`` x ``reference``'s."""
    side, ref = math.sqrt(box[2] * box[3]), math.sqrt(reference[2] * reference[3])
    scale = min(max(side, ref / limit), ref * limit) / side
    return resized(box, box[2] * scale, box[3] * scale)


def window_centres(height: int, width: int, side: float, overlap: float = OVERLAP) -> np.ndarray:
    """``[K, 2]`` (x, y) centres of square windows of ``side`` pixels tiling a ``height`` x ``width`` frame.

    Windows on the edge touch the border; the rest are spread evenly with a step of at most
    ``side * (1 - overlap)``. A frame axis shorter than ``side`` gets one window centred on it.
    """
    if side <= 0 or not 0 <= overlap < 1:
        raise ValueError(f"window side must be > 0 and overlap in [0, 1), got side={side}, overlap={overlap}")
    step = side * (1.0 - overlap)

    def axis(extent: int) -> np.ndarray:
        if extent <= side:
            return np.array([extent / 2.0])
        count = math.ceil((extent - side) / step - 1e-9) + 1
        return np.linspace(side / 2.0, extent - side / 2.0, count)

    xs, ys = np.meshgrid(axis(width), axis(height))
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


class RedetectScan:
    """One loss episode: the window layout, the round-robin cursor, the coverage and the pending candidate.

    ``box`` (kept as ``origin``) is the last confident box: its size fixes the windows' scale (``side =
    factor * sqrt(w * h)``) and its centre the order (nearest windows first).
    """

    def __init__(self, height: int, width: int, box: Box, factor: float, windows_per_frame: int,
                 interval: int = 1, crops: int = 0) -> None:
        if windows_per_frame < 1 or interval < 1 or crops < 0:
            raise ValueError(f"windows_per_frame and interval must be >= 1 and crops >= 0, got {windows_per_frame}, "
                             f"{interval}, {crops}")
        self.height, self.width = height, width
        self.origin = box
        self.target_size = (box[2], box[3])
        self.side = factor * math.sqrt(box[2] * box[3])
        centres = window_centres(height, width, self.side)
        here = np.array([box[0] + box[2] / 2.0, box[1] + box[3] / 2.0])
        self.centres = centres[np.argsort(np.hypot(*(centres - here).T), kind="stable")]
        self.windows_per_frame = windows_per_frame
        self.interval = interval
        self.crops = crops
        self._frames = 0  # lost frames laid out so far
        self._cursor = 0
        self._handed = 0  # windows handed out since the loss began
        self._rest = 0  # frames still to skip before the next windows
        self._covered = np.zeros((-(-height // _MASK_STEP), -(-width // _MASK_STEP)), bool)
        self.candidate: Box | None = None
        self.confirmed_frames = 0

    def __len__(self) -> int:
        return len(self.centres)

    @property
    def coverage(self) -> float:
        """Share of the frame searched by the windows since the loss began, in [0, 1]."""
        return float(self._covered.mean())

    def frame_sources(self) -> list[Box]:
        """This lost frame's search boxes: the lost search around ``origin`` and the next windows. Within a
        ``crops`` budget smaller than both, the lost search takes every other frame and the windows the rest of
        the budget (0: no budget, both every frame).
        """
        self._frames += 1
        if not self.crops or self.crops > self.windows_per_frame:
            return [self.origin, *self.next_sources()]
        if self._frames % 2:
            return [self.origin, *self.next_sources(self.crops - 1)]
        return self.next_sources(self.crops) or [self.origin]  # a frame resting between sweeps: the lost search

    def next_sources(self, count: int | None = None) -> list[Box]:
        """The next ``count`` (default ``windows_per_frame``) windows as target-sized boxes at their centres
        (``sample_target`` with the factor then crops exactly the window); the cursor wraps, so the frame is
        searched again and again. After the first full sweep, only every ``interval``-th frame gets windows
        (the others none), as each window costs a network pass.
        """
        if count == 0:
            return []
        if self._rest:
            self._rest -= 1
            return []
        count = min(self.windows_per_frame if count is None else count, len(self.centres))
        picks = [(self._cursor + k) % len(self.centres) for k in range(count)]
        self._cursor = (self._cursor + count) % len(self.centres)
        self._handed += count
        if self._handed >= len(self.centres):
            self._rest = self.interval - 1
        w, h = self.target_size
        return [(float(cx - w / 2.0), float(cy - h / 2.0), w, h) for cx, cy in self.centres[picks]]

    def search(self, sources: list[Box]) -> tuple[Box, ...]:
        """Record target-sized ``sources`` (the windows, and the lost search around the last box) as searched
        this frame: they count towards ``coverage``; returns their windows.
        """
        windows = tuple(self.window(source) for source in sources)
        for x, y, side, _ in windows:
            r0, r1 = max(0, int(y // _MASK_STEP)), max(0, math.ceil((y + side) / _MASK_STEP))
            c0, c1 = max(0, int(x // _MASK_STEP)), max(0, math.ceil((x + side) / _MASK_STEP))
            self._covered[r0:r1, c0:c1] = True
        return windows

    def window(self, source: Box) -> Box:
        """The square (x, y, side, side) in frame pixels that a window source box stands for."""
        cx, cy = source[0] + source[2] / 2.0, source[1] + source[3] / 2.0
        return (cx - self.side / 2.0, cy - self.side / 2.0, self.side, self.side)

    def propose(self, box: Box, score: float, threshold: float) -> bool:
        """The best window of this frame: a candidate when ``score`` reaches ``threshold``."""
        if score >= threshold:
            self.candidate, self.confirmed_frames = box, 0
            return True
        return False

    def confirm(self, box: Box, score: float, threshold: float, frames_needed: int) -> bool:
        """The candidate searched again this frame: True once it has scored ``frames_needed`` times in a
        row (the track resumes at ``box``); a miss drops it and the scan goes on.
        """
        if self.candidate is None:
            raise RuntimeError("RedetectScan.confirm without a candidate")
        if score < threshold:
            self.candidate, self.confirmed_frames = None, 0
            return False
        self.candidate, self.confirmed_frames = box, self.confirmed_frames + 1
        return self.confirmed_frames >= frames_needed
