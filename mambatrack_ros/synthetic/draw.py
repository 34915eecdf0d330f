"""Drawing primitives on linear-radiance float32 images (H, W, 3).

The renderer works in linear light so that lights add up the way photons do; these helpers are the few
operations it needs, each cheap enough to run many times per frame.
"""
from __future__ import annotations

import cv2
import numpy as np


def add_glow(img: np.ndarray, x: float, y: float, sigma: float, rgb: np.ndarray) -> None:
    """Add a Gaussian light blob centred at sub-pixel (x, y), clipped to the image, in place.

    Separable 1-D Gaussians keep it O(area) and exact at sub-pixel positions, which a blurred circle is not.
    """
    h, w = img.shape[:2]
    r = 3.0 * sigma
    x0, x1 = max(int(np.floor(x - r)), 0), min(int(np.ceil(x + r)) + 1, w)
    y0, y1 = max(int(np.floor(y - r)), 0), min(int(np.ceil(y + r)) + 1, h)
    if x0 >= x1 or y0 >= y1:
        return
    inv = -0.5 / (sigma * sigma)
    gx = np.exp(inv * (np.arange(x0, x1, dtype=np.float32) - np.float32(x)) ** 2)
    gy = np.exp(inv * (np.arange(y0, y1, dtype=np.float32) - np.float32(y)) ** 2)
    img[y0:y1, x0:x1] += (gy[:, None, None] * gx[None, :, None]) * np.asarray(rgb, np.float32)


def add_beam(img: np.ndarray, x: float, y: float, heading: float, length: float, width: float,
             rgb: np.ndarray) -> None:
    """Add a headlight-like cone: overlapping glows that widen and fade along `heading` (radians)."""
    steps = 8
    dx, dy = np.cos(heading), np.sin(heading)
    for k in range(1, steps + 1):
        f = k / steps
        add_glow(img, x + dx * length * f, y + dy * length * f, max(width * (0.6 + 1.2 * f), 0.7),
                 np.asarray(rgb, np.float32) * (1.1 - f) * (4.0 / steps))


def fill_polygon(img: np.ndarray, points: np.ndarray, rgb: np.ndarray) -> None:
    """Fill a convex polygon given in float pixel coordinates (sub-pixel via OpenCV's fixed point)."""
    shift = 4
    pts = np.round(np.asarray(points, np.float64) * (1 << shift)).astype(np.int32)
    cv2.fillConvexPoly(img, pts, tuple(float(c) for c in rgb), lineType=cv2.LINE_8, shift=shift)


def fill_ellipse(img: np.ndarray, cx: float, cy: float, ax: float, ay: float, angle_deg: float,
                 rgb: np.ndarray) -> None:
    """Fill an ellipse with sub-pixel centre and axes."""
    shift = 4
    s = 1 << shift
    cv2.ellipse(img, (int(round(cx * s)), int(round(cy * s))),
                (max(int(round(ax * s)), 1), max(int(round(ay * s)), 1)), angle_deg, 0.0, 360.0,
                tuple(float(c) for c in rgb), thickness=-1, lineType=cv2.LINE_8, shift=shift)


def motion_blur(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """Blur along the image-space displacement (dx, dy) seen during the exposure; returns a new image."""
    length = float(np.hypot(dx, dy))
    if length < 1.0:
        return img
    size = int(np.ceil(length)) | 1
    size += 2
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    shift = 4
    s = 1 << shift
    p0 = (int(round((c - dx / 2) * s)), int(round((c - dy / 2) * s)))
    p1 = (int(round((c + dx / 2) * s)), int(round((c + dy / 2) * s)))
    cv2.line(kernel, p0, p1, 1.0, thickness=1, lineType=cv2.LINE_AA, shift=shift)
    total = float(kernel.sum())
    if total <= 0.0:
        return img
    return cv2.filter2D(img, -1, kernel / total, borderType=cv2.BORDER_REFLECT)
