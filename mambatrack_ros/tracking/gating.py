"""Per-frame decision whether the low-light enhancer runs.

The paper's authors switched the enhancer per video by hand; a live tracker sees dusk, street lights and
headlights within one flight, so it decides per crop from the crop's own brightness.
"""
from __future__ import annotations

import cv2
import numpy as np

from mambatrack_ros.types import EnhanceMode


def crop_brightness(crop: np.ndarray, pad_mask: np.ndarray | None = None) -> float:
    """Mean of the RGB channels over the pixels inside the frame, in [0, 1].

    The same statistic as MLLE's illumination prior (channel mean). Padding is black and would make a
    target near the border look dark, so it is left out; a crop that is all padding counts as dark (0).
    """
    if pad_mask is None:
        return float(crop.mean()) / 255.0
    valid = np.logical_not(pad_mask)
    if not valid.any():
        return 0.0
    means = cv2.mean(crop, mask=valid.astype(np.uint8))
    return float(np.mean(means[: crop.shape[2]])) / 255.0


def should_enhance(mode: EnhanceMode, brightness: float, threshold: float) -> bool:
    """``auto`` enhances when the crop is darker than ``threshold`` (both in [0, 1])."""
    if mode is EnhanceMode.ALWAYS:
        return True
    if mode is EnhanceMode.NEVER:
        return False
    return brightness < threshold
