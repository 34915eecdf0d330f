"""Day-to-night teacher-student distillation on the visual stem (as UDAT adapts day trackers to night).

The teacher is the frozen, tracking-trained NanoTrack v3 backbone (``nanotrackv3.pth``) and sees the
**daylight** crop; the student is the model's own stem and sees the crop it trains on (darkened, maybe
enhanced). The student's features (``distilled_module``: the backbone part of a NanoTrack stem, the patch
projection of a patch stem) are pulled to the teacher's stride-16 features by cosine distance per position,
so the student learns night features that agree with what the day tracker sees. No labels are needed, so any
daylight pair takes part; pairs with no daylight original (generated night flights) are left out.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mambatrack_ros.model.stems import NANOTRACK_V3_CHANNELS, NanoTrackStem, load_nanotrack_stem


def distilled_module(stem: nn.Module) -> nn.Module:
    """The part of the stem whose output meets the teacher's: a NanoTrack stem's backbone (its neck, a
    projection that upstream never trained, is the student's own), else the whole stem.
    """
    return stem.features if isinstance(stem, NanoTrackStem) else stem


class StemDistillation(nn.Module):
    """Teacher (frozen, not saved with the model) and, when the widths differ, the student's projection."""

    def __init__(self, teacher_weights: str | Path, student_dim: int) -> None:
        super().__init__()
        teacher = NanoTrackStem()
        load_nanotrack_stem(teacher, teacher_weights)
        self._teacher = [teacher.eval().requires_grad_(False)]  # a list: not a submodule, so not in aux state
        self.proj = (nn.Identity() if student_dim == NANOTRACK_V3_CHANNELS
                     else nn.Conv2d(student_dim, NANOTRACK_V3_CHANNELS, 1))

    def loss(self, student_feats: list[Tensor], day_crops: list[Tensor], use: Tensor) -> Tensor:
        """Mean cosine distance over positions of the pairs in ``use``.

        ``student_feats``: the ``distilled_module`` maps of the training crops, ``(B, C, h, w)`` each;
        ``day_crops``: the same crops before darkening, ``(B, H, W, 3)`` uint8 RGB.
        """
        if not use.any() or not student_feats[0].requires_grad:  # no day crop, or the stem is frozen for now
            return sum(f.sum() for f in student_feats) * 0.0  # the same graph on every batch (DDP)
        idx = use.nonzero().flatten()
        teacher = self._teacher[0].to(student_feats[0].device)
        distances = []
        for feat, day in zip(student_feats, day_crops):
            with torch.no_grad():
                images = day[idx.to(day.device)].to(feat.device).permute(0, 3, 1, 2).float().div_(255.0)
                target = teacher.backbone(images)
            student = self.proj(feat[idx.to(feat.device)])
            distances.append(1.0 - F.cosine_similarity(student, target, dim=1).flatten())
        return torch.cat(distances).mean()
