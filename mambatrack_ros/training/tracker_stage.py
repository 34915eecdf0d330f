"""Stage 2: the tracker, on template/search pairs, with the paper's losses (L1 5, GIoU 2, focal 1.5).

The enhancer stays frozen here (it is trained in stage 1) unless `--train-only` names it. With `enhance_prob` > 0,
pairs whose search crop the runtime would enhance (`enhance_mode=auto`: brightness below the tracker's threshold)
go through it with that probability, so the tracker learns the enhanced look the node feeds it as well as the raw
one; an enhancer that trains then learns from the tracking loss through the frozen rest.
"""
from __future__ import annotations

import torch
from torch import nn

from mambatrack_ros.model.losses import generate_heatmap, tracking_loss
from mambatrack_ros.model.mambatrack import MambaTrack
from mambatrack_ros.tracking.tracker import TrackerConfig
from mambatrack_ros.training.distill import StemDistillation, distilled_module
from mambatrack_ros.training.teacher import OutputDistillation, capture_head_input, teacher_inputs


def xywh_to_cxcywh(box: torch.Tensor) -> torch.Tensor:
    return torch.cat([box[:, :2] + box[:, 2:] / 2, box[:, 2:]], dim=1)


def freeze_for_stage2(model: MambaTrack) -> None:
    """Enhancer always frozen; the language encoder too when the preset says so (the paper's setting)."""
    model.mlle.requires_grad_(False)
    if model.config.freeze_language:
        model.language.requires_grad_(False)


def train_only(model: MambaTrack, parts: list[str]) -> None:
    """Train the named children of ``model`` (e.g. ``box``, or ``mlle``, frozen otherwise) and freeze the rest, so a
    part learns on a validated network without changing it: the frozen parts' BatchNorms keep their statistics in
    training too.
    """
    children = dict(model.named_children())
    unknown = sorted(set(parts) - set(children))
    if unknown:
        raise ValueError(f"--train-only: {', '.join(unknown)} not a part of this model (parts: {', '.join(children)})")
    for name, child in children.items():
        child.requires_grad_(name in parts)
        if name in parts:
            continue
        for module in child.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.register_forward_pre_hook(_in_eval)


def _in_eval(module: nn.Module, args: tuple) -> None:
    module.training = False


def stem_schedule(model: MambaTrack, freeze_steps: int):
    """A per-step hook: the pretrained stem is frozen for the first ``freeze_steps`` steps (the new layers
    learn to read it first, as NanoTrack froze its backbone for 10 of 50 epochs), then trained.
    """
    def at_step(step: int) -> None:
        trainable = step >= freeze_steps
        if next(model.backbone.stem.parameters()).requires_grad != trainable:
            model.backbone.stem.requires_grad_(trainable)
    return at_step


class TrackerObjective(nn.Module):
    """Batch -> (loss, stats). Prompts are encoded inside forward, so DDP sees the language branch's use."""

    def __init__(self, model: MambaTrack, enhance_prob: float = 0.0,
                 enhance_threshold: float = TrackerConfig().enhance_threshold,
                 distill: StemDistillation | None = None, distill_weight: float = 1.0,
                 response_weight: float = 0.0, teacher: OutputDistillation | None = None,
                 teacher_weight: float = 1.0, gt_weight: float = 1.0):
        super().__init__()
        self.model, self.enhance_prob, self.enhance_threshold = model, enhance_prob, enhance_threshold
        self.distill, self.distill_weight, self.response_weight = distill, distill_weight, response_weight
        self.teacher, self.teacher_weight, self.gt_weight = teacher, teacher_weight, gt_weight
        self._stem_out: list[torch.Tensor] = []
        self._logits_out: list[torch.Tensor] = []
        self._head_in: list[torch.Tensor] = []
        if teacher is not None:
            teacher.check_student(model)
            capture_head_input(model, self._head_in)
        if distill is not None:  # the student's stem maps, template then search, of the forward just run
            distilled_module(model.backbone.stem).register_forward_hook(self._keep(self._stem_out))
            if distill.response:
                if model.backbone.ban is None:
                    raise ValueError("response distillation needs the ban matching aid (match: ...+ban)")
                model.backbone.ban.head.cls_logits.register_forward_hook(self._keep(self._logits_out))

    @staticmethod
    def _keep(into: list[torch.Tensor]):
        def hook(module: nn.Module, args: tuple, out: torch.Tensor) -> None:
            if module.training:  # not during validation, which runs thousands of frames between steps
                into.append(out)
        return hook

    def text_features(self, prompts: list[str], device: torch.device) -> torch.Tensor:
        """One batched encoding of the distinct prompts, gathered back to batch order."""
        distinct = sorted(set(prompts))
        feats = self.model.encode_text(*self.model.tokenize(distinct, device))
        return feats[torch.tensor([distinct.index(p) for p in prompts], device=device)]

    def maybe_enhance(self, images: torch.Tensor, pick: torch.Tensor) -> torch.Tensor:
        if not pick.any():
            return images
        trains = torch.is_grad_enabled() and any(p.requires_grad for p in self.model.mlle.parameters())
        with torch.set_grad_enabled(trains):  # the tracking loss reaches the enhancer only when it trains
            out = images.clone()
            out[pick] = self.model.enhance(images[pick]).clamp(0, 1)
        return out

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        device = next(self.model.parameters()).device
        template, search = batch["template"].to(device), batch["search"].to(device)
        if self.enhance_prob > 0:
            dark = batch["brightness"].to(device) < self.enhance_threshold
            pick = dark & (torch.rand(len(search), device=device) < self.enhance_prob)
            template, search = self.maybe_enhance(template, pick), self.maybe_enhance(search, pick)
        text = self.text_features(list(batch["prompt"]), device)
        self._stem_out.clear()
        self._logits_out.clear()
        self._head_in.clear()
        out = self.model(template, search, text)
        box = batch["box"].to(device)
        cfg = self.model.config
        heatmap = generate_heatmap(box, cfg.search_size, cfg.stride)
        loss, stats = tracking_loss(out, xywh_to_cxcywh(box), heatmap)
        loss = self.gt_weight * loss
        stats = {k: float(v) for k, v in stats.items()}
        if self.teacher is not None:
            answers, feat = self.teacher.answers(*teacher_inputs(template, search, batch), list(batch["prompt"]))
            imitation, teacher_stats = self.teacher.loss(out, self._head_in[0], answers, feat)
            loss = loss + self.teacher_weight * imitation
            stats.update(teacher_stats)
        if self.distill is not None:
            distill, response = self.distill.loss(self._stem_out, [batch["template_day"], batch["search_day"]],
                                                  batch["has_day"], self._logits_out[0] if self._logits_out else None)
            loss = loss + self.distill_weight * distill + self.response_weight * response
            stats["Loss/distill"] = float(distill.detach())
            if self.distill.response:
                stats["Loss/distill_response"] = float(response.detach())
        if self.teacher is not None or self.distill is not None or self.gt_weight != 1.0:
            stats["Loss/objective"] = float(loss.detach())  # Loss/total stays the ground-truth loss, comparable
        return loss, stats
