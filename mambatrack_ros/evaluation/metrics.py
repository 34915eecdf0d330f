"""One-pass evaluation (OPE) metrics, bit-for-bit with the toolkits the night UAV papers use.

MambaTrack's published numbers come from the MMOT toolkit (a got10k fork), so its conventions are the
defaults here: first frame forced to the ground truth, success = ``IoU > thr`` over 21 thresholds in
[0, 1] (AUC = the mean of the 21 values), precision = ``centre error <= 20 px`` with centre ``xy + (wh-1)/2``,
normalized precision = centre error with both centres divided by the ground-truth size. Two published
conventions exist for the normalized-precision *score* and both are reported, labelled:

* ``norm_precision`` — MMOT: the mean over the 51 bins 0.00..0.50 (its code calls it "AUC").
* ``norm_precision_at_020`` — pysot / UDAT toolkits: the curve at 0.20.

Because success uses a strict ``>``, not even a perfect tracker passes the last threshold (1.0), so a
perfect tracker's AUC is 20/21 ≈ 0.952 in every toolkit; precision and normalized precision reach 1.0.

Invalid ground-truth rows (non-finite, or width/height <= 0: target absent) are handled per ``invalid_gt``:

* ``"exclude"`` (default) — the rows are dropped, as got10k's UAV123 / LaSOT experiments do.
* ``"pysot"`` — kept in the denominator; they count as failures for success and as hits for precision
  (pysot sets IoU and centre distance to -1 there).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Literal, Sequence

import numpy as np

from mambatrack_ros.types import Box

SUCCESS_THRESHOLDS = np.linspace(0.0, 1.0, 21)
PRECISION_THRESHOLDS = np.arange(0, 51, dtype=float)
NORM_PRECISION_THRESHOLDS = np.arange(0, 51, dtype=float) / 100.0
PRECISION_AT_PX = 20
NORM_PRECISION_AT = 20  # index 20 of NORM_PRECISION_THRESHOLDS = 0.20

InvalidGT = Literal["exclude", "pysot"]
_EPS = np.finfo(float).eps


def _as_boxes(boxes: np.ndarray | Sequence[Sequence[float]], name: str) -> np.ndarray:
    arr = np.asarray(boxes, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"{name}: expected an [N, 4] array of x,y,w,h boxes, got shape {arr.shape}")
    return arr


def _pair(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, g = _as_boxes(pred, "pred"), _as_boxes(gt, "gt")
    if len(p) != len(g):
        raise ValueError(f"pred has {len(p)} boxes but gt has {len(g)}: one box per frame is required")
    return p, g


def valid_gt_mask(gt: np.ndarray) -> np.ndarray:
    """Frames whose ground truth describes a visible target (finite, positive size)."""
    g = _as_boxes(gt, "gt")
    return np.all(np.isfinite(g), axis=1) & (g[:, 2] > 0) & (g[:, 3] > 0)


def iou(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-frame IoU of x,y,w,h boxes, in [0, 1] (got10k ``rect_iou``, no +1 pixel convention)."""
    p, g = _pair(pred, gt)
    left = np.maximum(p[:, 0], g[:, 0])
    top = np.maximum(p[:, 1], g[:, 1])
    right = np.minimum(p[:, 0] + p[:, 2], g[:, 0] + g[:, 2])
    bottom = np.minimum(p[:, 1] + p[:, 3], g[:, 1] + g[:, 3])
    inter = np.maximum(right - left, 0.0) * np.maximum(bottom - top, 0.0)
    union = p[:, 2] * p[:, 3] + g[:, 2] * g[:, 3] - inter
    return np.clip(inter / (union + _EPS), 0.0, 1.0)


def _centres(boxes: np.ndarray) -> np.ndarray:
    return boxes[:, :2] + (boxes[:, 2:] - 1.0) / 2.0


def center_error(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-frame distance in pixels between box centres ``xy + (wh-1)/2``."""
    p, g = _pair(pred, gt)
    return np.linalg.norm(_centres(p) - _centres(g), axis=1)


def norm_center_error(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-frame centre distance with both centres divided by the ground-truth width and height."""
    p, g = _pair(pred, gt)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.linalg.norm((_centres(p) - _centres(g)) / g[:, 2:], axis=1)


def _prepare(pred: np.ndarray, gt: np.ndarray, force_first: bool,
             invalid_gt: InvalidGT) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply the first-frame rule and the invalid-GT policy; returns (pred, gt, valid mask)."""
    p, g = _pair(pred, gt)
    if len(g) == 0:
        raise ValueError("gt is empty: a sequence needs at least one frame")
    if invalid_gt not in ("exclude", "pysot"):
        raise ValueError(f"invalid_gt must be 'exclude' or 'pysot', got {invalid_gt!r}")
    p = p.copy()
    if force_first:
        p[0] = g[0]
    valid = valid_gt_mask(g)
    # A non-finite prediction is a tracker failure, never a crash: it matches nothing.
    p[~np.all(np.isfinite(p), axis=1)] = (-1e9, -1e9, 0.0, 0.0)
    if invalid_gt == "exclude":
        return p[valid], g[valid], np.ones(int(valid.sum()), dtype=bool)
    return p, g, valid


def _curve(values: np.ndarray, valid: np.ndarray, thresholds: np.ndarray, greater: bool,
           invalid_hit: bool) -> np.ndarray:
    if len(values) == 0:
        return np.zeros(len(thresholds))
    v = values[:, None]
    hits = (v > thresholds[None, :]) if greater else (v <= thresholds[None, :])
    hits[~valid] = invalid_hit
    return hits.mean(axis=0)


def success_curve(pred: np.ndarray, gt: np.ndarray, force_first: bool = True,
                  invalid_gt: InvalidGT = "exclude") -> np.ndarray:
    """Fraction of frames with ``IoU > t`` for each t in ``SUCCESS_THRESHOLDS`` (21 values)."""
    return ope_scores(pred, gt, force_first, invalid_gt).success


def precision_curve(pred: np.ndarray, gt: np.ndarray, force_first: bool = True,
                    invalid_gt: InvalidGT = "exclude") -> np.ndarray:
    """Fraction of frames with centre error ``<= t`` px for t = 0..50 (51 values)."""
    return ope_scores(pred, gt, force_first, invalid_gt).precision_curve


def norm_precision_curve(pred: np.ndarray, gt: np.ndarray, force_first: bool = True,
                         invalid_gt: InvalidGT = "exclude") -> np.ndarray:
    """Fraction of frames with normalized centre error ``<= t`` for t = 0.00..0.50 (51 values)."""
    return ope_scores(pred, gt, force_first, invalid_gt).norm_precision_curve


@dataclass(frozen=True)
class OPEScores:
    """Scores of one sequence, or the aggregate of many (curves averaged over sequences first)."""

    auc: float
    precision: float
    norm_precision: float
    norm_precision_at_020: float
    success_50: float
    success: np.ndarray = field(repr=False)
    precision_curve: np.ndarray = field(repr=False)
    norm_precision_curve: np.ndarray = field(repr=False)
    num_frames: int = 0
    num_sequences: int = 1

    @classmethod
    def from_curves(cls, success: np.ndarray, precision: np.ndarray, norm_precision: np.ndarray,
                    num_frames: int, num_sequences: int = 1) -> "OPEScores":
        """Derive every scalar from the three curves, so per-sequence and overall share one rule."""
        return cls(
            auc=float(np.mean(success)),
            precision=float(precision[PRECISION_AT_PX]),
            norm_precision=float(np.mean(norm_precision)),
            norm_precision_at_020=float(norm_precision[NORM_PRECISION_AT]),
            success_50=float(success[len(SUCCESS_THRESHOLDS) // 2]),
            success=np.asarray(success, dtype=float),
            precision_curve=np.asarray(precision, dtype=float),
            norm_precision_curve=np.asarray(norm_precision, dtype=float),
            num_frames=int(num_frames),
            num_sequences=int(num_sequences),
        )

    def to_dict(self, curves: bool = True) -> dict:
        """JSON-ready form (curves as lists)."""
        out: dict = {
            "auc": self.auc, "precision": self.precision, "norm_precision": self.norm_precision,
            "norm_precision_at_020": self.norm_precision_at_020, "success_50": self.success_50,
            "num_frames": self.num_frames, "num_sequences": self.num_sequences,
        }
        if curves:
            out["success_curve"] = self.success.tolist()
            out["precision_curve"] = self.precision_curve.tolist()
            out["norm_precision_curve"] = self.norm_precision_curve.tolist()
        return out


def ope_scores(pred: np.ndarray, gt: np.ndarray, force_first: bool = True,
               invalid_gt: InvalidGT = "exclude") -> OPEScores:
    """All OPE scores of one sequence; ``pred`` and ``gt`` are [N, 4] x,y,w,h, one row per frame."""
    p, g, valid = _prepare(pred, gt, force_first, invalid_gt)
    return OPEScores.from_curves(
        _curve(iou(p, g), valid, SUCCESS_THRESHOLDS, True, False),
        _curve(center_error(p, g), valid, PRECISION_THRESHOLDS, False, True),
        _curve(norm_center_error(p, g), valid, NORM_PRECISION_THRESHOLDS, False, True),
        num_frames=len(g),
    )


def score(boxes: dict[int, Box | None], groundtruth: dict[int, Box]) -> OPEScores | None:
    """OPE scores of boxes keyed by frame (a replay's or a live run's, by header stamp) over the frames that
    have ground truth, in stamp order; a frame without a box counts as a miss, the first one too. None when no
    frame has both.

    The first frame is not forced to its ground truth, as OPE on a benchmark does: here the track may start late
    (a ROI after the first frame, a dropped frame), and the frame it starts on reports the given box anyway.
    """
    stamps = sorted(s for s in boxes if s in groundtruth)
    if not stamps:
        return None
    nan = (np.nan,) * 4
    pred = np.array([boxes[s] if boxes[s] is not None else nan for s in stamps], np.float64)
    gt = np.array([groundtruth[s] for s in stamps], np.float64)
    return ope_scores(pred, gt, force_first=False)


def aggregate(scores: Iterable[OPEScores], total: int | None = None) -> OPEScores:
    """Overall scores: each curve is averaged over sequences, then the scalars are taken (MMOT order).

    ``total`` (>= the number of sequences given) divides by that many sequences instead, reproducing the
    MMOT attribute quirk where unselected sequences contribute zero rows.
    """
    items = list(scores)
    if not items:
        raise ValueError("aggregate needs at least one sequence's scores")
    n = len(items) if total is None else int(total)
    if n < len(items):
        raise ValueError(f"total={total} is smaller than the {len(items)} sequences given")
    return OPEScores.from_curves(
        np.sum([s.success for s in items], axis=0) / n,
        np.sum([s.precision_curve for s in items], axis=0) / n,
        np.sum([s.norm_precision_curve for s in items], axis=0) / n,
        num_frames=sum(s.num_frames for s in items),
        num_sequences=len(items),
    )
