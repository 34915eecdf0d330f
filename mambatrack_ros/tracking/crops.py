"""Square target-centred crops and the exact mapping between frame and crop coordinates.

OSTrack semantics (``lib/train/data/processing_utils.py``): a square of side ``sqrt(w*h) * area_factor``
centred on the box, zero padding where it leaves the frame, resized to ``output_size``. Two deliberate
refinements, shared by training and tracking because both call these functions:

- the crop is taken with one ``cv2.warpAffine`` at sub-pixel position, so the box centre lands exactly on
  the crop centre (OSTrack rounds the corner to whole pixels) and a huge box never allocates a huge padded
  intermediate image;
- ``box_to_crop`` and ``map_box_back`` use the same continuous coordinates (pixel ``i`` covers
  ``[i, i+1)``) as the warp, so each is the exact inverse of the other.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from mambatrack_ros.types import Box


def validate_box(box: Box, name: str = "box") -> Box:
    """Return ``box`` as four floats; a ValueError names the box when it is malformed or empty.

    Only an ordered sequence or array of real numbers: a set has no order, and a string or bytes of four
    characters, or four bools, would otherwise pass as numbers.
    """
    if isinstance(box, (str, bytes, bytearray, set, frozenset, dict)) or not hasattr(box, "__len__"):
        raise ValueError(f"{name} must be four numbers (x, y, w, h), got {box!r}")
    try:
        if any(isinstance(v, (bool, np.bool_)) for v in box):
            raise TypeError("a bool is not a coordinate")
        values = tuple(float(v) for v in box)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be four numbers (x, y, w, h), got {box!r}") from exc
    if len(values) != 4:
        raise ValueError(f"{name} needs 4 values (x, y, w, h), got {len(values)}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} {values} has a non-finite value")
    if values[2] <= 0 or values[3] <= 0:
        raise ValueError(f"{name} {values} needs width and height > 0")
    if not math.isfinite(values[2] * values[3]):  # a crop's side is sqrt(w * h): inf for such a box
        raise ValueError(f"{name} {values} is too large")
    return values  # type: ignore[return-value]


def crop_side(box: Box, area_factor: float) -> float:
    """Side in frame pixels of the square crop around ``box`` (the target side times ``area_factor``)."""
    return math.sqrt(box[2] * box[3]) * area_factor


def _crop_origin(source_box: Box, resize_factor: float, output_size: int) -> tuple[float, float]:
    """Frame coordinates of the crop's top-left corner (the crop is centred on ``source_box``)."""
    half_side = 0.5 * output_size / resize_factor
    return (source_box[0] + 0.5 * source_box[2] - half_side, source_box[1] + 0.5 * source_box[3] - half_side)


def sample_target(
    frame: np.ndarray, box: Box, area_factor: float, output_size: int
) -> tuple[np.ndarray, float, np.ndarray]:
    """Crop a square of ``area_factor`` times the target side around ``box`` and resize it.

    Returns ``(crop, resize_factor, pad_mask)``: the ``(output_size, output_size, C)`` crop (same dtype as
    ``frame``, zeros outside the frame), ``output_size / crop_side`` and a bool mask, True where the crop
    lies outside the frame (so statistics such as brightness can ignore the padding).
    """
    box = validate_box(box)
    if output_size < 1:
        raise ValueError(f"output_size must be at least 1, got {output_size}")
    if area_factor <= 0:
        raise ValueError(f"area_factor must be positive, got {area_factor}")
    side = crop_side(box, area_factor)
    resize_factor = output_size / side
    x0, y0 = _crop_origin(box, resize_factor, output_size)
    step = side / output_size  # frame pixels per crop pixel
    # Maps crop pixel indices to frame pixel indices (pixel centres at index + 0.5), as cv2.resize does.
    matrix = np.array([[step, 0.0, x0 + 0.5 * step - 0.5], [0.0, step, y0 + 0.5 * step - 0.5]])
    crop = cv2.warpAffine(
        np.ascontiguousarray(frame),
        matrix,
        (output_size, output_size),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    if crop.ndim == 2:  # cv2 drops a single channel axis
        crop = crop[:, :, None]
    centres = (np.arange(output_size) + 0.5) * step
    xs, ys = x0 + centres, y0 + centres
    pad_cols = (xs < 0) | (xs >= frame.shape[1])
    pad_rows = (ys < 0) | (ys >= frame.shape[0])
    pad_mask = pad_rows[:, None] | pad_cols[None, :]
    return crop, resize_factor, pad_mask


def box_to_crop(box: Box, source_box: Box, resize_factor: float, output_size: int) -> Box:
    """Where ``box`` (frame pixels) lies in the crop taken around ``source_box``, in crop pixels (x, y, w, h).

    Training uses this to place the ground truth in a (jittered) search crop.
    """
    x0, y0 = _crop_origin(source_box, resize_factor, output_size)
    return (
        (box[0] - x0) * resize_factor,
        (box[1] - y0) * resize_factor,
        box[2] * resize_factor,
        box[3] * resize_factor,
    )


def map_box_back(crop_box: Box, source_box: Box, resize_factor: float, output_size: int) -> Box:
    """Inverse of ``box_to_crop``: a box in crop pixels (x, y, w, h) back to frame pixels."""
    x0, y0 = _crop_origin(source_box, resize_factor, output_size)
    return (
        x0 + crop_box[0] / resize_factor,
        y0 + crop_box[1] / resize_factor,
        crop_box[2] / resize_factor,
        crop_box[3] / resize_factor,
    )


def resized(box: Box, width: float, height: float) -> Box:
    """``box`` with a new width and height about the same centre."""
    return (box[0] + (box[2] - width) / 2.0, box[1] + (box[3] - height) / 2.0, width, height)


def damp_size(box: Box, previous: Box, rate: float) -> Box:
    """Keep ``box``'s centre but apply only ``rate`` of its size change, geometrically (SiamRPN's size ``lr``).

    A scale prior for a weak size head: a one-frame overestimate widens the next search crop, which
    invites a larger estimate still; damping breaks that loop. ``rate=1`` returns ``box`` unchanged.
    """
    if rate >= 1.0:
        return box
    return resized(box, previous[2] * (box[2] / previous[2]) ** rate, previous[3] * (box[3] / previous[3]) ** rate)


def clip_box(box: Box, height: int, width: int, min_size: float = 10.0) -> Box:
    """Clip ``box`` to a ``height`` x ``width`` frame, keeping at least ``min_size`` pixels per side.

    OSTrack's ``clip_box(..., margin)``: a box that drifted out of the frame stays at its border with a
    usable size, so the next search crop still covers the frame.
    """
    min_w, min_h = float(min(min_size, width)), float(min(min_size, height))
    x1 = min(max(0.0, box[0]), width - min_w)
    y1 = min(max(0.0, box[1]), height - min_h)
    x2 = min(max(min_w, box[0] + box[2]), width)
    y2 = min(max(min_h, box[1] + box[3]), height)
    return (float(x1), float(y1), max(min_w, x2 - x1), max(min_h, y2 - y1))
