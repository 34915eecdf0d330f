"""Day-to-night teacher-student distillation on the visual stem (as UDAT adapts day trackers to night).

The teacher is the frozen, tracking-trained NanoTrack v3 backbone (``nanotrackv3.pth``) and sees the
**daylight** crop; the student is the model's own stem and sees the crop it trains on (darkened, maybe
enhanced). The student's features (``distilled_module``: the backbone part of a NanoTrack stem, the patch
projection of a patch stem) are pulled to the teacher's stride-16 features by cosine distance per position,
so the student learns night features that agree with what the day tracker sees. No labels are needed, so any
daylight pair takes part; pairs with no daylight original (generated night flights) are left out.

With ``response=True`` the student's response map is pulled to the teacher's as well: the foreground
probability of the student's ``ban`` aid (NanoTrack v3's head, fed the night crops through the student's stem)
to that of upstream's head on the teacher's day features, by binary cross-entropy at each of its 15x15 cells.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mambatrack_ros.model.ban import BanHead, load_nanotrack_head
from mambatrack_ros.model.stems import NANOTRACK_V3_CHANNELS, NanoTrackStem, load_nanotrack_stem


def distilled_module(stem: nn.Module) -> nn.Module:
    """The part of the stem whose output meets the teacher's: a NanoTrack stem's backbone (its neck, a
    projection that upstream never trained, is the student's own), else the whole stem.
    """
    return stem.features if isinstance(stem, NanoTrackStem) else stem


class StemDistillation(nn.Module):
    """Teacher (frozen, not saved with the model) and, when the widths differ, the student's projection."""

    def __init__(self, teacher_weights: str | Path, student_dim: int, response: bool = False) -> None:
        super().__init__()
        teacher = NanoTrackStem()
        load_nanotrack_stem(teacher, teacher_weights)
        self._teacher = [teacher.eval().requires_grad_(False)]  # a list: not a submodule, so not in aux state
        self._head: list[BanHead] = []
        if response:  # upstream's head on upstream's backbone: nothing folded in
            head = BanHead()
            load_nanotrack_head(head, teacher_weights)
            self._head.append(head.eval().requires_grad_(False))
        self.proj = (nn.Identity() if student_dim == NANOTRACK_V3_CHANNELS
                     else nn.Conv2d(student_dim, NANOTRACK_V3_CHANNELS, 1))

    @property
    def response(self) -> bool:
        """Whether the response map is distilled too."""
        return bool(self._head)

    def loss(self, student_feats: list[Tensor], day_crops: list[Tensor], use: Tensor,
             student_logits: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """(mean cosine distance over positions, response cross-entropy) over the pairs in ``use``.

        ``student_feats``: the ``distilled_module`` maps of the training crops, template then search,
        ``(B, C, h, w)`` each; ``day_crops``: the same crops before darkening, ``(B, H, W, 3)`` uint8 RGB;
        ``student_logits``: the ``ban`` aid's (background, foreground) logits ``(B, 2, 15, 15)``, when the response
        is distilled. A term with nothing to learn from is a zero on the same graph (DDP needs it every batch).
        """
        zero_feat = sum(f.sum() for f in student_feats) * 0.0
        zero_response = zero_feat if student_logits is None else student_logits.sum() * 0.0
        if not use.any():
            return zero_feat, zero_response
        idx = use.nonzero().flatten()
        teacher = self._teacher[0].to(student_feats[0].device)
        targets = []
        with torch.no_grad():
            for feat, day in zip(student_feats, day_crops):
                images = day[idx.to(day.device)].to(feat.device).permute(0, 3, 1, 2).float().div_(255.0)
                targets.append(teacher.backbone(images))
        feature = zero_feat
        if student_feats[0].requires_grad:  # not while the stem is frozen
            distances = [1.0 - F.cosine_similarity(self.proj(feat[idx.to(feat.device)]), target, dim=1).flatten()
                         for feat, target in zip(student_feats, targets)]
            feature = torch.cat(distances).mean()
        response = zero_response
        if self._head and student_logits is not None and student_logits.requires_grad:
            head = self._head[0].to(student_logits.device)
            with torch.no_grad():
                teacher_fg = head.cls_logits(head.class_tower(*targets)).softmax(dim=1)[:, 1]
            logits = student_logits[idx.to(student_logits.device)]
            response = F.binary_cross_entropy_with_logits(logits[:, 1] - logits[:, 0], teacher_fg)
        return feature, response
