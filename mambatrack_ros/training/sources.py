"""Where training pairs come from: annotated videos, still images, generated night flights, random patches.

Every source answers `sample(rng) -> RawPair`: two full frames (RGB uint8) with one box each, the prompt,
and whether the frames are daylight (so the night augmentation may darken them). Cropping, jitter and the
tensors are the sampler's job, so every source is cropped exactly like the tracker crops at run time.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol
from typing import Sequence as Seq

import cv2
import numpy as np

from mambatrack_ros.datasets.sequences import Sequence
from mambatrack_ros.types import GENERIC_PROMPT, Box


@dataclass(frozen=True)
class RawPair:
    template: np.ndarray
    template_box: Box
    search: np.ndarray
    search_box: Box
    prompt: str
    daylight: bool


def read_rgb(path: Path) -> np.ndarray:
    """Decode an image file to RGB uint8; a missing or unreadable file names the path."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


def pick_prompt(language: str = "", class_name: str = "") -> str:
    """The sequence's language description, else its class name, else the generic prompt."""
    return (language or "").strip() or (class_name or "").strip() or GENERIC_PROMPT


class Source(Protocol):
    name: str

    def sample(self, rng: np.random.Generator) -> RawPair: ...


@dataclass
class Clip:
    """One video for training: frames in memory (arrays) or on disk (paths), boxes `[N, 4]` xywh."""

    name: str
    frames: Seq[np.ndarray] | Seq[Path]
    boxes: np.ndarray
    prompt: str
    daylight: bool = True

    @classmethod
    def from_sequence(cls, seq: Sequence, daylight: bool = True) -> "Clip":
        """A dataset sequence on disk; its prompt is its language (loaders fill class names in there)."""
        if not seq.has_full_gt:
            raise ValueError(f"sequence {seq.name!r}: only {len(seq.gt)} of {len(seq)} frames annotated; "
                             "training needs a box per frame")
        return cls(seq.name, seq.frames, np.nan_to_num(seq.gt), pick_prompt(seq.language), daylight)

    def frame(self, i: int) -> np.ndarray:
        f = self.frames[i]
        return f if isinstance(f, np.ndarray) else read_rgb(Path(f))

    def visible(self) -> np.ndarray:
        return np.flatnonzero((self.boxes[:, 2] >= 2) & (self.boxes[:, 3] >= 2))


class ClipSource:
    """OSTrack-style pairs: a template frame and a search frame at most `max_gap` frames apart."""

    def __init__(self, name: str, clips: list[Clip], max_gap: int = 100):
        usable = [(c, c.visible()) for c in clips]
        self.clips = [(c, v) for c, v in usable if len(v) >= 2]
        if not self.clips:
            raise ValueError(f"source {name!r}: no clip with two or more frames where the target is visible")
        self.name, self.max_gap = name, max_gap

    def sample(self, rng: np.random.Generator) -> RawPair:
        clip, vis = self.clips[int(rng.integers(len(self.clips)))]
        t = int(vis[rng.integers(len(vis))])
        near = vis[(np.abs(vis - t) <= self.max_gap) & (vis != t)]
        s = int(near[rng.integers(len(near))]) if len(near) else t
        return RawPair(clip.frame(t), tuple(clip.boxes[t]), clip.frame(s), tuple(clip.boxes[s]), clip.prompt,
                       clip.daylight)


class StaticSource:
    """COCO-style still objects: the same image twice; the sampler's jitter makes the two views differ."""

    def __init__(self, name: str, images: list[Path], boxes: list[Box], prompts: list[str]):
        if not images:
            raise ValueError(f"source {name!r}: no images")
        self.name, self.images, self.boxes, self.prompts = name, images, boxes, prompts

    def sample(self, rng: np.random.Generator) -> RawPair:
        i = int(rng.integers(len(self.images)))
        img = read_rgb(self.images[i])
        return RawPair(img, self.boxes[i], img, self.boxes[i], self.prompts[i], True)


class PatchSource:
    """Self-supervised pairs from unlabelled photos: a random region is the target, the search frame is the
    photo under a random similarity warp. Teaches matching on real textures that no generator has.
    """

    def __init__(self, name: str, images: list[np.ndarray], daylight: bool = True):
        if not images:
            raise ValueError(f"source {name!r}: no images")
        self.name, self.images, self.daylight = name, images, daylight

    def sample(self, rng: np.random.Generator) -> RawPair:
        img = self.images[int(rng.integers(len(self.images)))]
        h, w = img.shape[:2]
        side = float(min(h, w)) * rng.uniform(0.06, 0.25)
        aspect = float(np.exp(rng.uniform(-0.7, 0.7)))
        bw, bh = side * np.sqrt(aspect), side / np.sqrt(aspect)
        x, y = rng.uniform(0, w - bw), rng.uniform(0, h - bh)
        cx, cy = x + bw / 2, y + bh / 2
        scale = float(np.exp(rng.normal(0, 0.15)))
        m = cv2.getRotationMatrix2D((cx, cy), float(rng.normal(0, 5)), scale)
        m[:, 2] += rng.normal(0, 0.4 * side, size=2)
        warped = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        ncx, ncy = m @ np.array([cx, cy, 1.0])
        return RawPair(img, (x, y, bw, bh), warped, (ncx - bw * scale / 2, ncy - bh * scale / 2, bw * scale,
                                                     bh * scale), GENERIC_PROMPT, self.daylight)
