"""Training curves as a PNG drawn with OpenCV (no plotting dependency for one chart)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
            (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # matplotlib's tab10, RGB
_FONT, _LEGEND_SCALE = cv2.FONT_HERSHEY_SIMPLEX, 0.5


def plot_curves(series: dict[str, list[tuple[int, float]]], path: str | Path, title: str = "",
                size: tuple[int, int] = (900, 500)) -> Path:
    """One panel, x = step, y = value (log scale when all positive and spanning > 10x); a legend per series."""
    pts = {k: np.asarray(v, dtype=np.float64) for k, v in series.items() if len(v)}
    legend = max((cv2.getTextSize(name, _FONT, _LEGEND_SCALE, 1)[0][0] for name in pts), default=0) + 20
    left, right, top, bottom = 70, max(170, legend), 40, 50
    w, h = size[0] + right - 170, size[1]  # the plot keeps its width; the legend gets what its names need
    img = np.full((h, w, 3), 255, np.uint8)
    path = Path(path)
    if not pts:
        cv2.imwrite(str(path), img)
        return path
    allv = np.concatenate([p[:, 1] for p in pts.values()])
    allv = allv[np.isfinite(allv)]
    log_y = bool(len(allv)) and allv.min() > 0 and allv.max() / allv.min() > 10
    fy = np.log10 if log_y else (lambda v: v)
    ys = fy(allv) if len(allv) else np.array([0.0, 1.0])
    x0 = min(p[0, 0] for p in pts.values())
    x1 = max(p[-1, 0] for p in pts.values())
    y0, y1 = float(ys.min()), float(ys.max())
    y0, y1 = (y0 - 0.5, y1 + 0.5) if y1 - y0 < 1e-9 else (y0, y1)
    x1 = x1 if x1 > x0 else x0 + 1

    def to_px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        px = left + (x - x0) / (x1 - x0) * (w - left - right)
        py = h - bottom - (fy(y) - y0) / (y1 - y0) * (h - top - bottom)
        return np.stack([px, py], 1).round().astype(np.int32)

    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    shown = set()
    for frac in np.linspace(0, 1, 5):
        yv, xv = y0 + frac * (y1 - y0), x0 + frac * (x1 - x0)
        py = int(h - bottom - frac * (h - top - bottom))
        label = f"{10 ** yv:.3g}" if log_y else f"{yv:.3g}"
        cv2.putText(img, label, (5, py + 4), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        step = int(round(xv))
        if step not in shown:  # a short run's ticks would repeat a step
            shown.add(step)
            px = int(left + (step - x0) / (x1 - x0) * (w - left - right))
            cv2.putText(img, str(step), (px - 15, h - bottom + 18), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (name, p) in enumerate(pts.items()):
        colour = _COLOURS[i % len(_COLOURS)][::-1]
        ok = np.isfinite(p[:, 1]) & ((p[:, 1] > 0) if log_y else True)
        if ok.any():
            cv2.polylines(img, [to_px(p[ok, 0], p[ok, 1])], False, colour, 2, cv2.LINE_AA)
        cv2.putText(img, name, (w - right + 10, top + 20 + 20 * i), _FONT, _LEGEND_SCALE, colour, 1, cv2.LINE_AA)
    cv2.putText(img, title + ("  (log y)" if log_y else ""), (left, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "step", (w // 2, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)
    return path
