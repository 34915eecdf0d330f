"""Success / precision plots drawn with OpenCV, so reports need no plotting library.

The look follows the OTB / MMOT figures: one curve per tracker, legend sorted by score with the score
in brackets (AUC for success, the 20 px value for precision, the MMOT mean for normalized precision).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

_W, _H = 800, 600
_LEFT, _RIGHT, _TOP, _BOTTOM = 80, 30, 50, 70
_FONT = cv2.FONT_HERSHEY_SIMPLEX
# BGR; chosen to stay apart in print and for common colour-vision deficiencies (Okabe-Ito).
_COLOURS = [(0, 0, 213), (178, 114, 0), (0, 159, 230), (115, 158, 0), (167, 121, 204), (233, 180, 86),
            (66, 228, 240), (0, 0, 0)]
_DASHES = [None, (14, 8), (4, 6)]


@dataclass(frozen=True)
class Curve:
    label: str
    score: float
    values: np.ndarray


def _to_px(x: float, y: float, x_max: float) -> tuple[int, int]:
    pw, ph = _W - _LEFT - _RIGHT, _H - _TOP - _BOTTOM
    return int(round(_LEFT + x / x_max * pw)), int(round(_TOP + (1.0 - y) * ph))


def _polyline(img: np.ndarray, pts: np.ndarray, colour: tuple[int, int, int], dash: tuple[int, int] | None) -> None:
    if dash is None:
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
        return
    on, off = dash
    carry = 0.0  # distance into the current dash period, carried across segments
    for a, b in zip(pts[:-1].astype(float), pts[1:].astype(float)):
        length = float(np.hypot(*(b - a)))
        pos = 0.0
        while pos < length:
            phase = carry % (on + off)
            step = min((on - phase) if phase < on else (on + off - phase), length - pos)
            if phase < on:
                p0, p1 = a + (b - a) * pos / length, a + (b - a) * (pos + step) / length
                cv2.line(img, tuple(int(v) for v in p0), tuple(int(v) for v in p1), colour, 2, cv2.LINE_AA)
            pos += step
            carry += step


def plot_curves(path: Path | str, title: str, x_label: str, y_label: str, thresholds: np.ndarray,
                curves: list[Curve], x_ticks: np.ndarray, legend_top: bool) -> Path:
    """Write one plot as PNG; the legend lists the best score first.

    ``legend_top``: put the legend top-right (the empty corner of falling success curves) rather than
    bottom-right (the empty corner of rising precision curves).
    """
    img = np.full((_H, _W, 3), 255, np.uint8)
    x_max = float(thresholds[-1])
    for t in x_ticks:  # grid and tick labels
        x0, _ = _to_px(float(t), 0, x_max)
        cv2.line(img, (x0, _TOP), (x0, _H - _BOTTOM), (225, 225, 225), 1)
        text = f"{t:g}"
        (tw, _), _ = cv2.getTextSize(text, _FONT, 0.45, 1)
        cv2.putText(img, text, (x0 - tw // 2, _H - _BOTTOM + 20), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for y in np.linspace(0, 1, 11):
        _, y0 = _to_px(0, float(y), x_max)
        cv2.line(img, (_LEFT, y0), (_W - _RIGHT, y0), (225, 225, 225), 1)
        cv2.putText(img, f"{y:.1f}", (_LEFT - 35, y0 + 5), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (_LEFT, _TOP), (_W - _RIGHT, _H - _BOTTOM), (0, 0, 0), 1)
    (tw, _), _ = cv2.getTextSize(title, _FONT, 0.7, 2)
    cv2.putText(img, title, ((_W - tw) // 2, 32), _FONT, 0.7, (0, 0, 0), 2, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(x_label, _FONT, 0.55, 1)
    cv2.putText(img, x_label, ((_W - tw) // 2, _H - 22), _FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    ylab = np.full((24, _H - _TOP - _BOTTOM, 3), 255, np.uint8)
    (tw, _), _ = cv2.getTextSize(y_label, _FONT, 0.55, 1)
    cv2.putText(ylab, y_label, ((ylab.shape[1] - tw) // 2, 17), _FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    img[_TOP:_H - _BOTTOM, 8:32] = cv2.rotate(ylab, cv2.ROTATE_90_COUNTERCLOCKWISE)

    # Colour and dash follow the input order, so a tracker looks the same in every plot of a report.
    styles = {id(c): (_COLOURS[i % len(_COLOURS)], _DASHES[(i // len(_COLOURS)) % len(_DASHES)])
              for i, c in enumerate(curves)}
    ranked = sorted(curves, key=lambda c: c.score, reverse=True)
    for i, curve in enumerate(ranked):
        colour, dash = styles[id(curve)]
        pts = np.array([_to_px(float(x), float(np.clip(y, 0, 1)), x_max)
                        for x, y in zip(thresholds, curve.values)], np.int32)
        _polyline(img, pts, colour, dash)
        lx = _W - _RIGHT - 260
        ly = _TOP + 22 + 22 * i if legend_top else _H - _BOTTOM - 22 * (len(ranked) - i) - 6
        legend_pts = np.array([[lx + 8, ly - 5], [lx + 40, ly - 5]], np.int32)
        _polyline(img, legend_pts, colour, dash)
        cv2.putText(img, f"{curve.label} [{curve.score:.3f}]"[:30], (lx + 48, ly), _FONT, 0.48, (0, 0, 0), 1,
                    cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write plot {path}")
    return path
