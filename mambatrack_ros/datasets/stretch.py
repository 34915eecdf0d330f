"""Stretched copies of tracking sequences: the validation set for target shapes the training data lack.

The 15 real training sequences show the size head few aspect ratios, so a tracker can score well on them while
boxing a wide or tall target with a training shape. Each sequence is written twice, ``factor`` x wide and
``factor`` x tall (bilinear), in the OTB layout ``mambatrack-eval`` reads (model card, Training, steps 6 and 10).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mambatrack_ros.datasets.sequences import load_dataset


def stretch_dataset(source: str | Path, out: str | Path, factor: float = 2.0) -> list[Path]:
    """Write ``<seq>_wide`` and ``<seq>_tall`` under ``out`` for every sequence of ``source`` (any layout)."""
    if factor <= 0:
        raise ValueError(f"stretch factor must be > 0, got {factor}")
    scales = {"wide": (factor, 1.0), "tall": (1.0, factor)}  # (x, y)
    written = []
    for seq in load_dataset(source):
        folders = {tag: Path(out) / f"{seq.name}_{tag}" for tag in scales}
        for folder in folders.values():
            (folder / "img").mkdir(parents=True, exist_ok=True)
        for frame in seq.frames:  # each frame read once, written once per stretch
            image = cv2.imread(str(frame), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"{frame}: not a readable image")
            for tag, (fx, fy) in scales.items():
                cv2.imwrite(str(folders[tag] / "img" / frame.name),
                            cv2.resize(image, None, fx=fx, fy=fy, interpolation=cv2.INTER_LINEAR))
        for tag, (fx, fy) in scales.items():
            np.savetxt(folders[tag] / "groundtruth_rect.txt", seq.gt * np.array([fx, fy, fx, fy]), fmt="%.2f",
                       delimiter=",")
        written += folders.values()
    return written
