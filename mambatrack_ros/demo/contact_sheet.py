"""The picture a person looks at after a run: a contact sheet of frames with boxes and enhanced crops,
an IoU-over-time strip, and the headline numbers; optionally an annotated video of every frame.

Pure numpy + OpenCV on RGB frames and boxes, so it draws any run (demo, replay) the same way.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mambatrack_ros.evaluation.metrics import iou
from mambatrack_ros.types import Box

GT_COLOUR = (60, 230, 60)  # RGB
PRED_COLOUR = (255, 60, 200)
TEXT_COLOUR = (235, 235, 235)
BACKGROUND = (24, 24, 28)


@dataclass(frozen=True)
class SheetFrame:
    """One frame of a run: what was seen, what was reported, what was true."""

    index: int
    frame: np.ndarray  # RGB uint8, as the camera recorded it
    truth: Box | None
    box: Box | None  # None: not processed, or no detection (lost)
    score: float | None = None
    enhanced: np.ndarray | None = None  # the enhanced search crop the node published, RGB
    processed: bool = True


def box_iou(a: Box | None, b: Box | None) -> float:
    """IoU of two boxes, 0 when either is missing (evaluation.metrics.iou semantics)."""
    if a is None or b is None:
        return 0.0
    return float(iou(np.array([a], np.float64), np.array([b], np.float64))[0])


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.45,
          colour: tuple[int, int, int] = TEXT_COLOUR) -> None:
    """Text on a dark box, legible over any frame."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = org
    cv2.rectangle(img, (x - 3, y - h - 3), (x + w + 3, y + base + 1), BACKGROUND, -1)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _rect(img: np.ndarray, box: Box | None, s: float, colour: tuple[int, int, int], thick: int = 2) -> None:
    if box is None:
        return
    x, y, w, h = (v * s for v in box)
    cv2.rectangle(img, (round(x), round(y)), (round(x + w), round(y + h)), colour, thick, cv2.LINE_AA)


def annotate(item: SheetFrame, width: int) -> np.ndarray:
    """The frame scaled to ``width`` with ground truth (green) and the reported box (magenta)."""
    s = width / item.frame.shape[1]
    img = cv2.resize(item.frame, (width, round(item.frame.shape[0] * s)), interpolation=cv2.INTER_AREA)
    _rect(img, item.truth, s, GT_COLOUR, 1)
    _rect(img, item.box, s, PRED_COLOUR, 2)
    return img


def _tile(item: SheetFrame, fps: float, width: int = 360) -> np.ndarray:
    frame = annotate(item, width)
    h = frame.shape[0]
    crop = np.zeros((h, h, 3), np.uint8)
    if item.enhanced is not None:
        crop = cv2.resize(item.enhanced, (h, h), interpolation=cv2.INTER_AREA)
    else:
        _text(crop, "no enhanced crop", (6, h // 2), 0.4)
    _text(crop, "enhanced crop", (6, 16), 0.4)
    caption = np.full((22, width + h, 3), BACKGROUND, np.uint8)
    iou = box_iou(item.box, item.truth)
    state = ("not processed" if not item.processed else "no target reported" if item.box is None
             else f"IoU {iou:.2f}" + (f"  score {item.score:.2f}" if item.score is not None else ""))
    _text(caption, f"#{item.index}  t={item.index / fps:.2f}s  {state}", (6, 16))
    return np.vstack([caption, np.hstack([frame, crop])])


def _strip(items: Sequence[SheetFrame], width: int, height: int = 110,
           occluded: Sequence[bool] | None = None) -> np.ndarray:
    """IoU of every frame (dots: processed frames), occluded frames shaded."""
    img = np.full((height, width, 3), BACKGROUND, np.uint8)
    n = max(len(items), 1)
    left, right, top, bottom = 40, 10, 18, 14
    x = lambda i: left + round(i * (width - left - right) / max(n - 1, 1))  # noqa: E731
    y = lambda v: top + round((1.0 - v) * (height - top - bottom))  # noqa: E731
    if occluded is not None:
        half = max(1, (width - left - right) // (2 * n))
        for i, occ in enumerate(occluded):
            if occ:
                cv2.rectangle(img, (x(i) - half, top), (x(i) + half, height - bottom), (70, 70, 80), -1)
    for v in (0.0, 0.5, 1.0):
        cv2.line(img, (left, y(v)), (width - right, y(v)), (60, 60, 66), 1)
        _text(img, f"{v:.1f}", (6, y(v) + 4), 0.35)
    pts = [(x(i), y(box_iou(it.box, it.truth))) for i, it in enumerate(items) if it.processed and it.truth]
    if len(pts) > 1:
        cv2.polylines(img, [np.array(pts, np.int32)], False, PRED_COLOUR, 1, cv2.LINE_AA)
    for p in pts:
        cv2.circle(img, p, 2, PRED_COLOUR, -1, cv2.LINE_AA)
    _text(img, "IoU with ground truth per frame (dots: frames the node processed; grey: target occluded)",
          (left, 13), 0.4)
    return img


def contact_sheet(items: Sequence[SheetFrame], fps: float, title: Sequence[str], tiles: int = 8,
                  columns: int = 2, occluded: Sequence[bool] | None = None) -> np.ndarray:
    """The sheet (RGB): ``title`` lines, ``tiles`` frames evenly spread over the processed ones, IoU strip."""
    processed = [it for it in items if it.processed] or list(items)
    pick = np.unique(np.round(np.linspace(0, len(processed) - 1, min(tiles, len(processed)))).astype(int))
    cells = [_tile(processed[i], fps) for i in pick]
    blank = np.full_like(cells[0], BACKGROUND)
    while len(cells) % columns:
        cells.append(blank)
    grid = np.vstack([np.hstack(cells[r:r + columns]) for r in range(0, len(cells), columns)])
    head = np.full((24 + 20 * len(title), grid.shape[1], 3), BACKGROUND, np.uint8)
    for i, line in enumerate(title):
        _text(head, line, (8, 20 + 20 * i), 0.5 if i == 0 else 0.45)
    legend = head[-22:]
    _text(legend, "green: ground truth   magenta: tracker output", (grid.shape[1] - 330, 16), 0.4)
    return np.vstack([head, grid, _strip(items, grid.shape[1], occluded=occluded)])


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    path = Path(path)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")
    return path


def write_video(path: str | Path, items: Sequence[SheetFrame], fps: float, width: int = 640) -> Path:
    """Every frame annotated, as an MPEG-4 video (OpenCV's built-in mp4v encoder)."""
    path = Path(path)
    first = annotate(items[0], width)
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (first.shape[1], first.shape[0]))
    if not out.isOpened():
        raise OSError(f"OpenCV cannot write the video {path}")
    try:
        for it in items:
            img = annotate(it, width)
            state = "not processed" if not it.processed else f"IoU {box_iou(it.box, it.truth):.2f}"
            _text(img, f"#{it.index} {state}", (8, 20))
            out.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    finally:
        out.release()
    return path
