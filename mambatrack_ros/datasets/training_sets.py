"""Training-only dataset layouts: TrackingNet, COCO, WebUAV-3M and LOL-style low/normal pairs.

Evaluation layouts (GOT-10k, LaSOT, OTB/UAV123, the night sets) live in `datasets.sequences`; these are
the extra sources the paper trains on. Videos come back as `sequences.Sequence` like every other layout.
Loaders only index files (paths, boxes, text); pixels are read lazily by the training sources, so a
million-frame set costs no memory up front.
"""
from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mambatrack_ros.datasets.sequences import Sequence, read_boxes

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


@dataclass(frozen=True)
class StaticObject:
    """One object in one still image (COCO): trained as a pair of two augmented views of the image."""

    image: Path
    box: tuple[float, float, float, float]
    class_name: str = ""


@dataclass(frozen=True)
class LowLightPair:
    """A low-light image and its normal-light reference (LOL layout)."""

    low: Path
    normal: Path
    split: str = field(default="train")


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def _frame_key(path: Path) -> tuple[int, str]:
    """Numeric order for names like 0.jpg, 10.jpg (TrackingNet does not zero-pad)."""
    digits = re.findall(r"\d+", path.stem)
    return (int(digits[-1]) if digits else -1, path.name)


def _first_line(path: Path) -> str:
    return path.read_text(errors="replace").strip().splitlines()[0].strip() if path.is_file() else ""


def _trim(frames: list[Path], gt: np.ndarray, name: str) -> tuple[tuple[Path, ...], np.ndarray]:
    """Some releases have a frame more or fewer than boxes; keep the common prefix and say so."""
    n = min(len(frames), len(gt))
    if n != len(frames) or n != len(gt):
        log.warning("%s: %d frames but %d boxes; using the first %d", name, len(frames), len(gt), n)
    return tuple(frames[:n]), gt[:n]


def load_trackingnet(root: str | Path) -> list[Sequence]:
    """TrackingNet: `TRAIN_k/frames/<seq>/<i>.jpg` and `TRAIN_k/anno/<seq>.txt` (or one chunk as root)."""
    root = Path(root)
    chunks = sorted(p for p in root.iterdir() if (p / "anno").is_dir()) if not (root / "anno").is_dir() else [root]
    if not chunks:
        raise FileNotFoundError(f"{root}: no TrackingNet chunk (a folder with anno/ and frames/) found")
    records = []
    for chunk in chunks:
        for anno in sorted((chunk / "anno").glob("*.txt")):
            folder = chunk / "frames" / anno.stem
            if not folder.is_dir():
                log.warning("TrackingNet %s: no frames folder %s; skipped", anno.stem, folder)
                continue
            frames, gt = _trim(sorted(_images(folder), key=_frame_key), read_boxes(anno), anno.stem)
            records.append(Sequence(name=f"{chunk.name}/{anno.stem}", frames=frames, gt=gt, dataset="trackingnet"))
    return records


def load_webuav3m(root: str | Path) -> list[Sequence]:
    """WebUAV-3M: `<root>/<class>_<id>/img/*.jpg`, `groundtruth_rect.txt`, `language.txt`.

    `language` is the first line of language.txt, else the class name: the folder name without its
    trailing `_<id>` ("baseball_bat_3" -> "baseball bat"), so the prompt is never empty.
    """
    root = Path(root)
    records = []
    for folder in sorted(p for p in root.iterdir() if (p / "groundtruth_rect.txt").is_file()):
        img = folder / "img" if (folder / "img").is_dir() else folder / "imgs"
        frames, gt = _trim(_images(img), read_boxes(folder / "groundtruth_rect.txt"), folder.name)
        class_name = folder.name.rsplit("_", 1)[0].replace("_", " ") if "_" in folder.name else folder.name
        language = _first_line(folder / "language.txt") or class_name
        records.append(Sequence(folder.name, frames, gt, language=language, dataset="webuav3m"))
    if not records:
        raise FileNotFoundError(f"{root}: no WebUAV-3M sequence (<seq>/groundtruth_rect.txt) found")
    return records


def load_coco(root: str | Path, split: str = "train2017", min_side: float = 8.0) -> list[StaticObject]:
    """COCO: `annotations/instances_<split>.json` and images in `<split>/` or `images/<split>/`.

    Crowd regions and objects smaller than `min_side` pixels are skipped (they make no usable template).
    """
    root = Path(root)
    ann_path = root / "annotations" / f"instances_{split}.json"
    if not ann_path.is_file():
        raise FileNotFoundError(f"{ann_path}: COCO instances file not found")
    image_dir = root / split if (root / split).is_dir() else root / "images" / split
    data = json.loads(ann_path.read_text())
    names = {c["id"]: c["name"] for c in data.get("categories", [])}
    files = {im["id"]: im["file_name"] for im in data["images"]}
    objects = []
    for ann in data["annotations"]:
        x, y, w, h = (float(v) for v in ann["bbox"])
        if ann.get("iscrowd", 0) or min(w, h) < min_side:
            continue
        objects.append(StaticObject(image_dir / files[ann["image_id"]], (x, y, w, h),
                                    names.get(ann["category_id"], "")))
    return objects


_LOW = ("low",)
_NORMAL = ("high", "normal", "gt")


def load_lol_pairs(root: str | Path) -> list[LowLightPair]:
    """LOL-v1 (`our485|eval15/{low,high}`) and LOL-v2 (`Train|Test/{Low,Normal}`): pairs by file number.

    The split is "test" for folders named eval*/test*, else "train".
    """
    root = Path(root)
    pairs = []
    for low_dir in sorted(p for p in root.rglob("*") if p.is_dir() and p.name.lower() in _LOW):
        normal_dir = next((low_dir.parent / n for n in _sibling_names(low_dir.parent) if n.lower() in _NORMAL), None)
        if normal_dir is None:
            log.warning("%s: no normal-light sibling folder (high/normal/gt); skipped", low_dir)
            continue
        by_key = {_frame_key(p)[0]: p for p in _images(normal_dir)}
        split = "test" if re.match(r"(eval|test)", low_dir.parent.name.lower()) else "train"
        for low in _images(low_dir):
            normal = by_key.get(_frame_key(low)[0])
            if normal is None:
                log.warning("%s: no normal-light image with the same number in %s", low, normal_dir)
                continue
            pairs.append(LowLightPair(low, normal, split))
    if not pairs:
        raise FileNotFoundError(f"{root}: no LOL-style low/normal image pairs found")
    return pairs


def _sibling_names(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.is_dir())
