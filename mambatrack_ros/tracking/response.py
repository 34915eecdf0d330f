"""Turning the head's maps into one box and one confidence (OSTrack ``cal_bbox`` with a cosine window)."""
from __future__ import annotations

import math

import torch


def hann2d(size: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """``[1, 1, size, size]`` raised-cosine window, zero-free (OSTrack ``hann2d(centered=True)``).

    It penalises peaks far from the previous position: the motion prior of a tracker with no motion model.
    """
    k = torch.arange(1, size + 1, dtype=torch.float32, device=device)
    hann = 0.5 * (1.0 - torch.cos(2.0 * math.pi * k / (size + 1)))
    return (hann[:, None] * hann[None, :]).view(1, 1, size, size)


def decode_response(
    score_map: torch.Tensor,
    size_map: torch.Tensor,
    offset_map: torch.Tensor,
    window: torch.Tensor | None = None,
) -> tuple[tuple[float, float, float, float], float]:
    """The peak of ``score_map * window`` decoded to ``(cx, cy, w, h)`` normalised to the search crop.

    Returns the box and the **raw** score at that peak, so the confidence is not lowered just because the
    target moved away from the crop centre. Maps are ``[1, 1|2, F, F]`` (batch of one).
    """
    feat = score_map.shape[-1]
    response = score_map if window is None else score_map * window
    idx = int(torch.argmax(response.flatten()))
    row, col = divmod(idx, feat)
    offset = offset_map[0, :, row, col]
    size = size_map[0, :, row, col]
    values = torch.stack([(col + offset[0]) / feat, (row + offset[1]) / feat, size[0], size[1]]).tolist()
    return (values[0], values[1], values[2], values[3]), float(score_map[0, 0, row, col])
