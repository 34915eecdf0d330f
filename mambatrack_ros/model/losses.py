"""Training losses of OSTrack with MambaTrack's weights: L = 5 L1 + 2 GIoU + 1.5 focal.

The focal loss (alpha 2, beta 4) is CenterNet's, on OSTrack's Gaussian heatmap target.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

L1_WEIGHT = 5.0
GIOU_WEIGHT = 2.0
FOCAL_WEIGHT = 1.5


def _gaussian_radius(w: Tensor, h: Tensor, min_overlap: float = 0.7) -> Tensor:
    """CornerNet's radius (the version OSTrack uses: min of the three roots (b + sqrt(b^2 - 4ac)) / 2)."""
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1 ** 2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + torch.sqrt(b2 ** 2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + torch.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return torch.minimum(r1, torch.minimum(r2, r3))


def generate_heatmap(boxes_xywh_norm: Tensor, search_size: int = 256, stride: int = 16) -> Tensor:
    """(B, 4) normalised (x, y, w, h) boxes -> (B, S, S) Gaussian targets, S = search_size // stride.

    As OSTrack's `generate_heatmap`: centre rounded to the map cell, radius from `_gaussian_radius`
    (truncated to int), sigma = (2r + 1) / 6, window of +-r cells, values below eps * max dropped.
    """
    size = search_size // stride
    boxes = boxes_xywh_norm.detach().float().cpu() * size
    wh = boxes[:, 2:]
    centers = torch.round(boxes[:, :2] + wh / 2)
    radius = _gaussian_radius(wh[:, 0], wh[:, 1]).clamp(min=0).to(torch.int64).float()
    sigma = (2 * radius + 1) / 6
    grid = torch.arange(size, dtype=torch.float32)
    dx = grid[None, None, :] - centers[:, 0, None, None]
    dy = grid[None, :, None] - centers[:, 1, None, None]
    r = radius[:, None, None]
    g = torch.exp(-(dx ** 2 + dy ** 2) / (2 * sigma[:, None, None] ** 2))
    inside = (dx.abs() <= r) & (dy.abs() <= r) & (g >= torch.finfo(torch.float32).eps)
    return torch.where(inside, g, torch.zeros_like(g)).to(boxes_xywh_norm.device)


def focal_loss(pred: Tensor, target: Tensor, alpha: float = 2.0, beta: float = 4.0) -> Tensor:
    """CenterNet focal loss; pred (sigmoid scores) and target of the same shape; normalised by #positives."""
    pred = pred.clamp(min=1e-12)
    pos = target.eq(1).float()
    neg = target.lt(1).float()
    pos_loss = (torch.log(pred) * (1 - pred) ** alpha * pos).sum()
    neg_loss = (torch.log((1 - pred).clamp(min=1e-12)) * pred ** alpha * (1 - target) ** beta * neg).sum()
    num_pos = pos.sum()
    return -(pos_loss + neg_loss) / num_pos.clamp(min=1.0)


def cxcywh_to_xyxy(b: Tensor) -> Tensor:
    cx, cy, w, h = b.unbind(-1)
    return torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], dim=-1)


def giou(pred_xyxy: Tensor, gt_xyxy: Tensor) -> tuple[Tensor, Tensor]:
    """Per-box generalised IoU and IoU."""
    area_p = (pred_xyxy[:, 2:] - pred_xyxy[:, :2]).clamp(min=0).prod(-1)
    area_g = (gt_xyxy[:, 2:] - gt_xyxy[:, :2]).clamp(min=0).prod(-1)
    inter = (torch.minimum(pred_xyxy[:, 2:], gt_xyxy[:, 2:]) - torch.maximum(pred_xyxy[:, :2], gt_xyxy[:, :2]))
    inter = inter.clamp(min=0).prod(-1)
    union = area_p + area_g - inter
    iou = inter / union.clamp(min=1e-7)
    hull = (torch.maximum(pred_xyxy[:, 2:], gt_xyxy[:, 2:]) - torch.minimum(pred_xyxy[:, :2], gt_xyxy[:, :2]))
    hull = hull.clamp(min=0).prod(-1)
    return iou - (hull - union) / hull.clamp(min=1e-7), iou


def tracking_loss(outputs: dict[str, Tensor], gt_boxes_cxcywh_norm: Tensor,
                  gt_heatmap: Tensor) -> tuple[Tensor, dict[str, float]]:
    """Total loss and its parts. outputs: the model's dict; gt boxes (B, 4) cxcywh in [0, 1] of the
    search crop; gt_heatmap (B, S, S) or (B, 1, S, S) from `generate_heatmap`.
    """
    pred = cxcywh_to_xyxy(outputs["pred_boxes"])
    if not torch.isfinite(pred).all():
        raise ValueError("tracking_loss: pred_boxes has non-finite values")
    gt = cxcywh_to_xyxy(gt_boxes_cxcywh_norm.to(pred.dtype)).clamp(0.0, 1.0)
    giou_val, iou = giou(pred, gt)
    giou_loss = (1 - giou_val).mean()
    l1 = torch.nn.functional.l1_loss(pred, gt)
    score = outputs["score_map"]
    focal = focal_loss(score, gt_heatmap.reshape(score.shape).to(score.dtype))
    loss = L1_WEIGHT * l1 + GIOU_WEIGHT * giou_loss + FOCAL_WEIGHT * focal
    stats = {"Loss/total": float(loss.detach()), "Loss/giou": float(giou_loss.detach()),
             "Loss/l1": float(l1.detach()), "Loss/location": float(focal.detach()),
             "IoU": float(iou.detach().mean())}
    if not math.isfinite(stats["Loss/total"]):
        raise ValueError(f"tracking_loss: non-finite loss {stats}")
    return loss, stats
