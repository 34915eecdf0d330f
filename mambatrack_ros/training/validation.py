"""OPE scores of the network being trained, through the runtime `Tracker` (so validation measures exactly
what the node will do: crops, enhancer gating, Hanning window, lost handling).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from torch import nn

from mambatrack_ros.evaluation.metrics import aggregate, ope_scores
from mambatrack_ros.tracking.tracker import Tracker, TrackerConfig
from mambatrack_ros.training.data_spec import read_sequences
from mambatrack_ros.training.sources import Clip
from mambatrack_ros.training.synthetic_cache import load_cache


def load_val_clips(path: str | Path) -> list[Clip]:
    """A synthetic cache folder (true boxes kept, occluded frames included) or sequence folders."""
    path = Path(path)
    if any(path.glob("*.npy")):
        return load_cache(path, hide_occluded=False)
    return [Clip.from_sequence(s) for s in read_sequences(path)]


def track_clip(tracker: Tracker, clip: Clip, max_frames: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Predicted and ground-truth boxes of one OPE run (first frame = ground truth)."""
    n = len(clip.frames) if not max_frames else min(max_frames, len(clip.frames))
    gt = clip.boxes[:n]
    tracker.initialize(clip.frame(0), tuple(float(v) for v in gt[0]), clip.prompt)
    pred = [gt[0]] + [np.asarray(tracker.update(clip.frame(i)).box) for i in range(1, n)]
    tracker.reset()
    return np.asarray(pred, dtype=float), gt


def validate_tracker(model: nn.Module, clips: list[Clip], max_frames: int = 0,
                     config: TrackerConfig = TrackerConfig()) -> dict[str, float]:
    """Mean OPE AUC / precision over `clips` (curves averaged over sequences first, as the toolkits do)."""
    tracker = Tracker(config, model=model)
    scores = [ope_scores(*track_clip(tracker, c, max_frames)) for c in clips]
    overall = aggregate(scores)
    return {"auc": overall.auc, "precision": overall.precision, "norm_precision": overall.norm_precision}
