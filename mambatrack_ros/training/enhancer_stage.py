"""Stage 1: the low-light enhancer (MLLE), L1 between its output and the normal-light image, optionally with
the frozen stem's features of the two pulled together.

Pairs are darkened-day crops (the seeded simulation of `datasets.darken` applied to real daylight frames)
and, when given, LOL-style captured pairs. Held-out pairs score PSNR / SSIM against per-image gamma
correction, the baseline an enhancer has to beat to earn its latency.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from mambatrack_ros.datasets.darken import DarkenConfig, darken
from mambatrack_ros.model.mambatrack import MambaTrack
from mambatrack_ros.training.image_metrics import gamma_correct, psnr, ssim
from mambatrack_ros.training.sampling import to_tensor
from mambatrack_ros.training.sources import read_rgb

ImageRef = np.ndarray | Path


@dataclass(frozen=True)
class EnhancerData:
    """Normal-light images to darken, and captured (low, normal) pairs; arrays or paths."""

    day: list[ImageRef]
    captured: list[tuple[ImageRef, ImageRef]]


def _load(ref: ImageRef) -> np.ndarray:
    return ref if isinstance(ref, np.ndarray) else read_rgb(Path(ref))


def random_crop_pair(low: np.ndarray, normal: np.ndarray, rng: np.random.Generator, size: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The same square region of both images (side 0.5x-2x `size`, resized to `size`), so the enhancer
    sees objects at the scales tracker crops show them.
    """
    h, w = low.shape[:2]
    side = int(min(h, w, max(16, size * np.exp(rng.uniform(np.log(0.5), np.log(2.0))))))
    y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    out = [cv2.resize(np.ascontiguousarray(im[y:y + side, x:x + side]), (size, size),
                      interpolation=cv2.INTER_AREA) for im in (low, normal)]
    if rng.random() < 0.5:
        out = [np.ascontiguousarray(o[:, ::-1]) for o in out]
    return out[0], out[1]


MILD = DarkenConfig(exposure=(0.5, 1.0), gamma=(1.0, 1.1))
"""Barely dark pairs: they teach the enhancer to leave well-lit content (lamps, headlights, sky) alone
instead of over-amplifying it into clipped, colour-shifted highlights."""


class EnhancerPairs(Dataset):
    """Item `i` (fixed by (seed, i)): a (low, normal) crop pair, darkened-day or captured; a `mild_prob`
    share of the darkened pairs uses the `MILD` look.
    """

    def __init__(self, data: EnhancerData, size: int = 128, length: int = 10**9, seed: int = 0,
                 darken_cfg: DarkenConfig = DarkenConfig(), mild_prob: float = 0.0):
        if not data.day and not data.captured:
            raise ValueError("EnhancerPairs: no daylight images and no captured pairs given")
        self.data, self.size, self.length, self.seed, self.darken_cfg = data, size, length, seed, darken_cfg
        self.mild_prob = mild_prob

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        rng = np.random.default_rng([self.seed, index])
        n_day, n_cap = len(self.data.day), len(self.data.captured)
        k = int(rng.integers(n_day + n_cap))
        if k < n_day:
            normal = _load(self.data.day[k])
            low, normal = random_crop_pair(normal, normal, rng, self.size)
            mild = self.mild_prob > 0 and rng.random() < self.mild_prob
            low = darken(low, rng, MILD if mild else self.darken_cfg)
        else:
            low_ref, normal_ref = self.data.captured[k - n_day]
            low, normal = random_crop_pair(_load(low_ref), _load(normal_ref), rng, self.size)
        return {"low": to_tensor(low), "normal": to_tensor(normal)}


class EnhancerObjective(nn.Module):
    """L1 to the normal-light crop and, with ``feature_weight`` > 0, the tracker's own stem reading the enhanced
    crop as it reads the normal-light one (1 - cosine per position of the stride-16 maps; the stage freezes the
    stem with ``tracker_stage.train_only``, so its BatchNorm statistics stay the tracker's). Why: the tracker reads
    the enhancer's output, and a crop close in pixels can still be far in the features the tracker matches (UDAT
    adapts a day tracker to night on features, not pixels).
    """

    def __init__(self, model: MambaTrack, feature_weight: float = 0.0):
        super().__init__()
        self.model = model
        self.feature_weight = feature_weight

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        device = next(self.model.parameters()).device
        out = self.model.enhance(batch["low"].to(device))
        l1 = nn.functional.l1_loss(out, batch["normal"].to(device))
        if self.feature_weight <= 0:
            return l1, {"l1": float(l1.detach())}
        stem = self.model.backbone.stem
        with torch.no_grad():
            target = stem(batch["normal"].to(device))
        feature = (1.0 - nn.functional.cosine_similarity(stem(out), target, dim=1)).mean()
        loss = l1 + self.feature_weight * feature
        return loss, {"l1": float(l1.detach()), "feature": float(feature.detach())}


def held_out_pairs(data: EnhancerData, count: int, size: int = 256, seed: int = 12345) -> list[tuple[np.ndarray,
                                                                                                       np.ndarray]]:
    """A fixed set of (low, normal) uint8 pairs for validation; the same seed gives the same set."""
    ds = EnhancerPairs(data, size=size, seed=seed)
    pairs = []
    for i in range(count):
        item = ds[i]
        pairs.append(tuple((t.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                           for t in (item["low"], item["normal"])))
    return pairs


def enhance_uint8(model: MambaTrack, images: list[np.ndarray], device: torch.device) -> list[np.ndarray]:
    with torch.no_grad():
        batch = torch.stack([to_tensor(im) for im in images]).to(device)
        out = model.enhance(batch).clamp(0, 1)
    return [(o.permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8) for o in out]


def image_scores(pairs: list[tuple[np.ndarray, np.ndarray]], enhance: Callable[[list[np.ndarray]],
                 list[np.ndarray]]) -> dict[str, float]:
    """PSNR / SSIM of the enhancer, of gamma correction and of the raw low image, on the same pairs."""
    lows, normals = [p[0] for p in pairs], [p[1] for p in pairs]
    outs = [o for i in range(0, len(lows), 8) for o in enhance(lows[i:i + 8])]
    gammas = [gamma_correct(im) for im in lows]
    scores = {}
    for name, preds in (("enhancer", outs), ("gamma", gammas), ("input", lows)):
        scores[f"psnr_{name}"] = float(np.mean([psnr(p, n) for p, n in zip(preds, normals)]))
        scores[f"ssim_{name}"] = float(np.mean([ssim(p, n) for p, n in zip(preds, normals)]))
    return scores


def contact_sheet(model: MambaTrack, images: list[np.ndarray], device: torch.device | str = "cpu",
                  width: int = 320) -> tuple[np.ndarray, list[dict[str, float]]]:
    """Rows of input | gamma correction | enhancer for unpaired low-light photos (RGB uint8), plus each
    image's no-reference figures: mean brightness and RMS contrast (0-255) of the three.
    """
    rows, stats = [], []
    for image in images:
        h = max(4, int(round(image.shape[0] * width / image.shape[1] / 4)) * 4)
        small = cv2.resize(image, (width, h), interpolation=cv2.INTER_AREA)
        [enhanced] = enhance_uint8(model, [small], torch.device(device))
        views = [small, gamma_correct(small), enhanced]
        stats.append({f"{k}_{name}": float(f(v)) for name, v in zip(("input", "gamma", "enhancer"), views)
                      for k, f in (("brightness", np.mean), ("contrast", lambda x: cv2.cvtColor(
                          x, cv2.COLOR_RGB2GRAY).std()))})
        rows.append(np.concatenate(views, axis=1))
    sheet = np.concatenate([cv2.copyMakeBorder(r, 0, 4, 0, 0, cv2.BORDER_CONSTANT, value=(255, 255, 255))
                            for r in rows], axis=0)
    for i, label in enumerate(("input", "gamma correction", "MLLE")):
        cv2.putText(sheet, label, (i * width + 6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 0), 1,
                    cv2.LINE_AA)
    return sheet, stats
