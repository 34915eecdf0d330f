"""OPE scores of the network being trained, through the runtime `Tracker` (so validation measures exactly
what the node will do: crops, enhancer gating, Hanning window, lost handling).
"""
from __future__ import annotations

from collections.abc import Sequence as SequenceABC
from dataclasses import replace
from pathlib import Path

import numpy as np
from torch import nn

from mambatrack_ros.datasets.darken import SequenceDarkener
from mambatrack_ros.evaluation.metrics import aggregate, ope_scores
from mambatrack_ros.evaluation.runner import sequence_seed
from mambatrack_ros.tracking.tracker import Tracker, TrackerConfig
from mambatrack_ros.training.data_spec import read_sequences
from mambatrack_ros.training.sources import Clip
from mambatrack_ros.training.synthetic_cache import load_cache


class _DarkenedFrames(SequenceABC):
    """A clip's frames as the evaluation's darkened-day protocol shows them, darkened when read."""

    def __init__(self, clip: Clip, darkener: SequenceDarkener) -> None:
        self.clip, self.darkener = clip, darkener

    def __len__(self) -> int:
        return len(self.clip.frames)

    def __getitem__(self, i: int) -> np.ndarray:  # type: ignore[override]
        return self.darkener(self.clip.frame(i), i)


def load_val_clips(path: str | Path, darken_seed: int | None = None) -> list[Clip]:
    """A synthetic cache folder (true boxes kept, occluded frames included) or sequence folders; with
    ``darken_seed``, each clip darkened exactly as ``mambatrack-eval --protocol darkened --darken-seed`` does.
    """
    path = Path(path)
    clips = load_cache(path, hide_occluded=False) if any(path.glob("*.npy")) else [
        Clip.from_sequence(s) for s in read_sequences(path)]
    if darken_seed is None:
        return clips
    return [replace(c, frames=_DarkenedFrames(c, SequenceDarkener(sequence_seed(darken_seed, c.name))),
                    daylight=False) for c in clips]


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


def validate_sets(model: nn.Module, sets: dict[str, list[Clip]], max_frames: int = 0,
                  config: TrackerConfig = TrackerConfig()) -> dict[str, float]:
    """Each set's OPE scores (``auc/<set>``, ...) and ``auc``, the mean of the sets' AUCs: 2 real sequences
    count as much as 20 generated flights, as in the model card's choice between checkpoints.
    """
    out: dict[str, float] = {}
    for name, clips in sets.items():
        out.update({f"{k}/{name}": v for k, v in validate_tracker(model, clips, max_frames, config).items()})
    out["auc"] = float(np.mean([out[f"auc/{name}"] for name in sets]))
    return out
