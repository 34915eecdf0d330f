"""The debug picture: the frame with the box, prompt, score, state and re-detection windows (pure OpenCV, no ROS)."""
from __future__ import annotations

import cv2
import numpy as np

from mambatrack_ros.types import Box

_COLOURS = {"tracking": (40, 220, 40), "lost": (230, 40, 40), "redetecting": (240, 140, 30),
            "idle": (200, 200, 200)}  # RGB
_WINDOW_COLOUR = (250, 230, 60)


def draw_overlay(frame: np.ndarray, box: Box | None, state: str, score: float | None, prompt: str,
                 track_id: str, enhanced: bool, searched: tuple[Box, ...] = (), coverage: float = 0.0) -> np.ndarray:
    """A copy of ``frame`` with the annotation; line and text sizes follow the frame size so 4K stays legible.

    ``searched``: the re-detection windows of this frame (thin outlines); ``coverage`` is printed while
    re-detecting.
    """
    out = frame.copy()
    height, width = out.shape[:2]
    scale = max(0.4, min(width, height) / 720.0)
    thick = max(1, round(2 * scale))
    colour = _COLOURS.get(state, (255, 255, 0))
    for x, y, w, h in searched:
        cv2.rectangle(out, (round(x), round(y)), (round(x + w), round(y + h)), _WINDOW_COLOUR, 1, cv2.LINE_AA)
    if box is not None:
        x, y, w, h = box
        dashed = state in ("lost", "redetecting")  # last confident box while lost: drawn, but not current
        p0, p1 = (round(x), round(y)), (round(x + w), round(y + h))
        if dashed:
            _dashed_rectangle(out, p0, p1, colour, thick)
        else:
            cv2.rectangle(out, p0, p1, colour, thick, cv2.LINE_AA)
    parts = [state]
    if track_id:
        parts.append(f"#{track_id}")
    if score is not None:
        parts.append(f"{score:.2f}")
    if state == "redetecting":
        parts.append(f"{coverage:.0%} searched")
    parts.append("MLLE on" if enhanced else "MLLE off")
    lines = [" ".join(parts)] + ([prompt[:60]] if prompt else [])
    for i, text in enumerate(lines):
        origin = (round(8 * scale), round((24 + 26 * i) * scale))
        cv2.putText(out, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
        cv2.putText(out, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, colour, thick, cv2.LINE_AA)
    return out


def _dashed_rectangle(img: np.ndarray, p0: tuple[int, int], p1: tuple[int, int], colour: tuple[int, int, int],
                      thick: int, dash: int = 8) -> None:
    (x0, y0), (x1, y1) = p0, p1
    for a, b, fixed, horizontal in ((x0, x1, y0, True), (x0, x1, y1, True), (y0, y1, x0, False),
                                    (y0, y1, x1, False)):
        for s in range(a, b, 2 * dash):
            e = min(s + dash, b)
            pt0, pt1 = ((s, fixed), (e, fixed)) if horizontal else ((fixed, s), (fixed, e))
            cv2.line(img, pt0, pt1, colour, thick, cv2.LINE_AA)
