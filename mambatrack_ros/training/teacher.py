"""Output distillation from a frozen tracker: the student answers on its crops as the teacher does by day.

Why: every training run that learned from the ground truth alone moved the network towards the generated flights
and away from real footage (model card, steps 12, 13, 16). A trained tracker's own answers are a target that does
not move it: the teacher, a checkpoint that tracks well in daylight, sees each pair's daylight crops, and the
student, seeing the same pair darkened and enhanced (or, when it is smaller, the same crops), is pulled to the
teacher's fused search features, score map and box maps. A student of the teacher's architecture warm-started from
it starts at its optimum by day, so only what differs at night moves it; a shallower student learns to stand in for
the teacher. Pairs with no daylight original (the generated night flights) show the teacher the student's input.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mambatrack_ros.model.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, resolve_checkpoint
from mambatrack_ros.model.mambatrack import MambaTrack

_EPS = 1e-6


def _load_teacher(path: str | Path, device: torch.device) -> MambaTrack:
    """The teacher checkpoint; a file that is not one of ours (NanoTrack's .pth, which --distill takes, is the
    likely mix-up) gets that said, not torch's advice on unpickling it.
    """
    try:
        read_checkpoint(path)
    except CheckpointError:
        what = "not a mambatrack_ros checkpoint" if resolve_checkpoint(path).is_file() else "file not found"
        raise CheckpointError(f"--teacher {path}: {what}; it takes a tracker checkpoint such as the shipped "
                              "tiny.pt") from None
    return load_checkpoint(str(path), device=str(device))


class OutputDistillation:
    """The frozen teacher (not a submodule: nothing of it is trained or saved) and the loss against it."""

    def __init__(self, path: str | Path, device: torch.device) -> None:
        self.teacher: MambaTrack = _load_teacher(path, device).eval().requires_grad_(False)
        self._feat: list[Tensor] = []
        self.teacher.head.register_forward_pre_hook(lambda module, args: self._feat.append(args[0]))

    def check_student(self, student: MambaTrack) -> None:
        """The features and maps must be compared cell by cell: same crops, grid and width."""
        fields = ("template_size", "search_size", "stride", "embed_dim")
        pairs = {f: (getattr(student.config, f), getattr(self.teacher.config, f)) for f in fields}
        wrong = [f"{f} {mine} != {theirs}" for f, (mine, theirs) in pairs.items() if mine != theirs]
        if wrong:
            raise ValueError("--teacher: the student's crops or features differ from the teacher's: "
                             + ", ".join(wrong))

    @torch.no_grad()
    def answers(self, template: Tensor, search: Tensor, prompts: list[str]) -> tuple[dict[str, Tensor], Tensor]:
        """The teacher's outputs (``MambaTrack.forward``) and the fused features its head read."""
        self._feat.clear()
        text = self.teacher.encode_text(*self.teacher.tokenize(prompts, template.device))
        out = self.teacher(template, search, text)
        return out, self._feat[-1]

    def loss(self, student: dict[str, Tensor], student_feat: Tensor, teacher: dict[str, Tensor],
             teacher_feat: Tensor) -> tuple[Tensor, dict[str, float]]:
        """Features (MSE over the teacher's mean square) + score maps (BCE on the teacher's probabilities) + size
        and offset maps (L1, each cell weighted by the teacher's score, so the target's cells count, not the sky's).
        """
        feat = (student_feat - teacher_feat).pow(2).mean() / teacher_feat.pow(2).mean().clamp_min(_EPS)
        score_s = student["score_map"].clamp(_EPS, 1.0 - _EPS)
        score = F.binary_cross_entropy(score_s, teacher["score_map"])
        weight = teacher["score_map"] / teacher["score_map"].sum(dim=(2, 3), keepdim=True).clamp_min(_EPS)
        box = sum(((student[k] - teacher[k]).abs() * weight).sum(dim=(2, 3)).mean() for k in ("size_map", "offset_map"))
        total = feat + score + box
        return total, {"Loss/teacher_feat": float(feat.detach()), "Loss/teacher_score": float(score.detach()),
                       "Loss/teacher_box": float(box.detach())}


def teacher_inputs(student_template: Tensor, student_search: Tensor, batch: dict) -> tuple[Tensor, Tensor]:
    """Each pair's daylight crops where it has them (``keep_day``), else the student's own input."""
    has_day = batch["has_day"].to(student_search.device)
    out = []
    for student, day in ((student_template, batch["template_day"]), (student_search, batch["search_day"])):
        day = day.to(student.device).permute(0, 3, 1, 2).float().div_(255.0)
        out.append(torch.where(has_day[:, None, None, None], day, student.detach()))
    return out[0], out[1]


def capture_head_input(model: nn.Module, into: list[Tensor]) -> None:
    """Keep the fused features the student's centre head reads, in training forwards only."""
    def hook(module: nn.Module, args: tuple) -> None:
        if module.training:
            into.append(args[0])
    model.head.register_forward_pre_hook(hook)
