"""Training pairs as in OSTrack: jittered search crops, un-jittered templates, boxes in crop coordinates.

Crops come from `tracking.crops.sample_target`, the function the tracker uses at run time, so the network
sees at training exactly the geometry (context factor, padding, resize) it sees when it tracks.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from mambatrack_ros.datasets.darken import DarkenConfig, apply_params, sample_params
from mambatrack_ros.tracking.crops import box_to_crop, sample_target
from mambatrack_ros.tracking.gating import crop_brightness
from mambatrack_ros.training.sources import RawPair, Source
from mambatrack_ros.types import Box


@dataclass(frozen=True)
class PairConfig:
    """OSTrack / Mamba_FETrack processing settings (template 2x context at 128, search 4x at 256)."""

    template_size: int = 128
    search_size: int = 256
    template_factor: float = 2.0
    search_factor: float = 4.0
    scale_jitter: float = 0.25
    center_jitter: float = 3.0
    aspect_jitter: float = 0.0
    """Log-normal sigma of a stretch of both frames of a pair (wider by sqrt(a), lower by sqrt(a), the area
    kept): a few real sequences show the size head few target shapes, so it learns theirs instead of
    reading the shape from the template; stretched pairs show it new ones. 0 = off."""
    dark_prob: float = 0.5
    gray_prob: float = 0.05
    darken: DarkenConfig = DarkenConfig()


def jitter_box(box: Box, rng: np.random.Generator, scale_jitter: float, center_jitter: float) -> Box:
    """OSTrack `_get_jittered_box`: log-normal size jitter, then a centre shift of up to
    `center_jitter * sqrt(area) / 2` in each direction.
    """
    x, y, w, h = box
    wh = np.array([w, h]) * np.exp(rng.standard_normal(2) * scale_jitter)
    max_off = float(np.sqrt(wh.prod())) * center_jitter
    c = np.array([x + w / 2, y + h / 2]) + max_off * (rng.random(2) - 0.5)
    return (float(c[0] - wh[0] / 2), float(c[1] - wh[1] / 2), float(wh[0]), float(wh[1]))


def stretch_pair(pair: RawPair, aspect: float) -> RawPair:
    """Both frames and boxes of ``pair`` stretched to ``aspect`` times their width-to-height ratio."""
    sx, sy = float(np.sqrt(aspect)), float(1.0 / np.sqrt(aspect))

    def frame(image: np.ndarray) -> np.ndarray:
        size = (max(1, round(image.shape[1] * sx)), max(1, round(image.shape[0] * sy)))
        return cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)

    def box(b: Box) -> Box:
        return (b[0] * sx, b[1] * sy, b[2] * sx, b[3] * sy)

    return replace(pair, template=frame(pair.template), search=frame(pair.search),
                   template_box=box(pair.template_box), search_box=box(pair.search_box))


def crop_pair(pair: RawPair, cfg: PairConfig, rng: np.random.Generator
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Template crop, search crop (uint8 RGB), the search-crop GT box (normalised xywh) and the search
    crop's padding mask (the tracker's enhancer gating ignores padding).

    None when the jitter pushed the target out of the search crop (OSTrack resamples those).
    """
    if cfg.aspect_jitter > 0:
        pair = stretch_pair(pair, float(np.exp(np.clip(rng.standard_normal(), -2.0, 2.0) * cfg.aspect_jitter)))
    template, _, _ = sample_target(pair.template, pair.template_box, cfg.template_factor, cfg.template_size)
    jittered = jitter_box(pair.search_box, rng, cfg.scale_jitter, cfg.center_jitter)
    search, factor, pad = sample_target(pair.search, jittered, cfg.search_factor, cfg.search_size)
    gt = np.asarray(box_to_crop(pair.search_box, jittered, factor, cfg.search_size)) / cfg.search_size
    cx, cy = gt[0] + gt[2] / 2, gt[1] + gt[3] / 2
    if not (0.0 < cx < 1.0 and 0.0 < cy < 1.0) or gt[2] <= 0 or gt[3] <= 0:
        return None
    return template, search, gt, pad


def night_look(crops: list[np.ndarray], rng: np.random.Generator, cfg: DarkenConfig) -> list[np.ndarray]:
    """Darken the crops of one pair under one night look (same exposure and cast, fresh noise per crop).

    Crops, not full frames, are darkened: a 256x256 crop costs ~5 ms, a 1280x720 frame ~0.1 s.
    """
    params = sample_params(rng, cfg)
    return [apply_params(c, params, rng) for c in crops]


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """HWC uint8 RGB -> CHW float in [0, 1], the model's input convention."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)


class PairDataset(Dataset):
    """A mix of sources with weights; the draw of item `i` is fixed by (seed, i), so DDP ranks (which ask for
    disjoint indices) never share a pair and a resumed run continues with the pairs it would have drawn.
    """

    def __init__(self, sources: list[tuple[Source, float]], cfg: PairConfig, length: int, seed: int = 0,
                 keep_day: bool = False):
        if not sources:
            raise ValueError("PairDataset: no training source given")
        weights = np.array([w for _, w in sources], dtype=np.float64)
        if (weights <= 0).any():
            raise ValueError(f"PairDataset: source weights must be positive, got {weights.tolist()}")
        self.sources = [s for s, _ in sources]
        self.p = weights / weights.sum()
        self.cfg, self.length, self.seed = cfg, length, seed
        self.keep_day = keep_day  # also return the crops before darkening (the distillation teacher's input)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        rng = np.random.default_rng([self.seed, index])
        for _ in range(20):
            src = int(rng.choice(len(self.sources), p=self.p))
            pair = self.sources[src].sample(rng)
            cropped = crop_pair(pair, self.cfg, rng)
            if cropped is not None:
                break
        else:
            raise RuntimeError(f"PairDataset: 20 draws in a row gave no usable pair (last source "
                               f"{self.sources[src].name!r}); check its boxes")
        template, search, gt, pad = cropped
        day_crops = (template, search)
        night = not pair.daylight
        if pair.daylight and rng.random() < self.cfg.dark_prob:
            template, search = night_look([template, search], rng, self.cfg.darken)
            night = True
        if rng.random() < self.cfg.gray_prob:
            template, search = (np.repeat(c.mean(axis=2, keepdims=True), 3, axis=2).astype(np.uint8)
                                for c in (template, search))
        item = {"template": to_tensor(template), "search": to_tensor(search),
                "box": torch.from_numpy(gt.astype(np.float32)), "prompt": pair.prompt, "source": src, "night": night,
                "brightness": crop_brightness(search, pad)}
        if self.keep_day:
            item.update(template_day=torch.from_numpy(np.ascontiguousarray(day_crops[0])),
                        search_day=torch.from_numpy(np.ascontiguousarray(day_crops[1])), has_day=pair.daylight)
        return item
