"""`--data KIND[=PATH][:WEIGHT]` entries -> training sources, one obvious spelling per dataset layout.

Tracker kinds: `synthetic` (cached generated night flights; PATH = cache folder), `seq` (any layout
`datasets.sequences` reads: GOT-10k, LaSOT, OTB/UAV123, the night sets, or one sequence folder),
`trackingnet`, `webuav3m`, `coco` (still objects), `patches` (unlabelled photos, random-region pairs).
Enhancer kinds: `day` (normal-light frames to darken: a sequence folder, a dataset or an image folder) and
`lol` (captured low/normal pairs).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from mambatrack_ros.cli_args import in_range
from mambatrack_ros.datasets.sequences import Sequence, load_dataset, load_sequence
from mambatrack_ros.datasets.training_sets import (
    IMAGE_SUFFIXES,
    load_coco,
    load_lol_pairs,
    load_trackingnet,
    load_webuav3m,
)
from mambatrack_ros.training.sources import Clip, ClipSource, PatchSource, Source, StaticSource, pick_prompt, read_rgb

TRACKER_KINDS = ("synthetic", "seq", "trackingnet", "webuav3m", "coco", "patches")
ENHANCER_KINDS = ("day", "lol")
_SPEC = re.compile(r"^(?P<kind>[a-z0-9_]+)(=(?P<path>.+?))?(:(?P<weight>[^:/]*))?$")  # a weight has no "/"


@dataclass(frozen=True)
class DataSpec:
    kind: str
    path: str
    weight: float


def parse_spec(text: str, kinds: tuple[str, ...]) -> DataSpec:
    m = _SPEC.match(text.strip())
    if not m or m["kind"] not in kinds:
        raise ValueError(f"--data {text!r}: expected KIND[=PATH][:WEIGHT] with KIND one of {', '.join(kinds)}")
    if m["kind"] != "synthetic" and not m["path"]:
        raise ValueError(f"--data {text!r}: {m['kind']} needs a path (KIND=PATH)")
    return DataSpec(m["kind"], m["path"] or "", 1.0 if m["weight"] is None else _weight(text, m["weight"]))


def _weight(text: str, weight: str) -> float:
    """Positive and finite in both stages: a source of weight 0 would never be drawn."""
    try:
        value = float(weight)
    except ValueError:
        value = math.nan
    if not in_range(value, positive=True):
        raise ValueError(f"--data {text!r}: weight {weight!r} is not a number > 0")
    return value


def read_sequences(path: str | Path) -> list[Sequence]:
    """One sequence folder (has groundtruth_rect.txt) or a whole dataset root."""
    path = Path(path)
    return [load_sequence(path)] if (path / "groundtruth_rect.txt").is_file() else load_dataset(path)


def image_files(path: str | Path) -> list[Path]:
    path = Path(path)
    if path.is_file():
        return [path]
    files = sorted(p for p in path.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FileNotFoundError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def build_tracker_source(spec: DataSpec, synthetic_loader) -> Source:
    """`synthetic_loader(path) -> list[Clip]` is injected so this module needs no generator at import."""
    name = f"{spec.kind}={spec.path}" if spec.path else spec.kind
    if spec.kind == "synthetic":
        return ClipSource(name, synthetic_loader(spec.path), max_gap=60)
    if spec.kind == "seq":
        return ClipSource(name, [Clip.from_sequence(s) for s in read_sequences(spec.path)], max_gap=100)
    if spec.kind == "trackingnet":
        return ClipSource(name, [Clip.from_sequence(s) for s in load_trackingnet(spec.path)], max_gap=100)
    if spec.kind == "webuav3m":
        return ClipSource(name, [Clip.from_sequence(s) for s in load_webuav3m(spec.path)], max_gap=100)
    if spec.kind == "coco":
        objs = load_coco(spec.path)
        return StaticSource(name, [o.image for o in objs], [o.box for o in objs],
                            [pick_prompt(class_name=o.class_name) for o in objs])
    if spec.kind == "patches":
        return PatchSource(name, [read_rgb(p) for p in image_files(spec.path)])
    raise ValueError(f"unknown tracker data kind {spec.kind!r}")


def split_day_frames(spec: DataSpec, held_out: float = 0.2) -> tuple[list[Path], list[Path]]:
    """(train, held-out) normal-light frames. A sequence's last `held_out` share of frames is held out
    whole (neighbouring frames are near-duplicates, so an interleaved split would leak).
    """
    path = Path(spec.path)
    groups = [list(s.frames) for s in read_sequences(path)] if _has_sequences(path) else [image_files(path)]
    train, val = [], []
    for frames in groups:
        cut = max(1, int(round(len(frames) * (1 - held_out))))
        train += frames[:cut]
        val += frames[cut:]
    return train, val


def _has_sequences(path: Path) -> bool:
    return (path / "groundtruth_rect.txt").is_file() or any((p / "groundtruth_rect.txt").is_file()
                                                            for p in path.iterdir() if p.is_dir())


def split_lol(spec: DataSpec) -> tuple[list[tuple[Path, Path]], list[tuple[Path, Path]]]:
    pairs = load_lol_pairs(spec.path)
    return ([(p.low, p.normal) for p in pairs if p.split == "train"],
            [(p.low, p.normal) for p in pairs if p.split == "test"])
