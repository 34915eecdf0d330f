"""Writing a tracking sequence (frames, prompt, first-frame ROI, ground truth) as a bag in our layout.

Converters, the synthetic generator and the demo all produce their bags here, so every bag our tools make
has the same topics and timing: the prompt 2 ms and the ROI 1 ms before the first frame (so a player or
a replay delivers them first), images at the frame rate, and ground truth with its image's stamp.
"""
from __future__ import annotations

import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from mambatrack_ros.bag import topics as T
from mambatrack_ros.bag.io import BagWriter
from mambatrack_ros.cli_args import in_range
from mambatrack_ros.types import Box
from msg_adapters import box_to_roi, make_header, make_string, rgb_to_compressed, rgb_to_image
from msg_adapters.detections import make_detection

DEFAULT_START_NS = 1_750_000_000 * 1_000_000_000
"""Record time of the first frame: fixed, so the same input makes the same bag."""


def frame_stamp(index: int, fps: float, start_ns: int = DEFAULT_START_NS) -> int:
    """Record time (and header stamp) of frame ``index`` at ``fps``."""
    return int(start_ns + round(index * 1e9 / fps))


def valid_box(box: Sequence[float] | None) -> bool:
    """A ground-truth row that describes a visible target (UAV123 marks absence with NaN rows)."""
    return box is not None and bool(np.all(np.isfinite(box))) and box[2] > 0 and box[3] > 0


def write_tracking_bag(path: str | Path, frames: Iterable[np.ndarray], fps: float, *, prompt: str = "",
                       init_box: Box | None = None, groundtruth: np.ndarray | None = None,
                       storage: str = "mcap", compressed: bool = False, frame_id: str = "camera",
                       start_ns: int = DEFAULT_START_NS, jpeg_quality: int = 90) -> int:
    """Write the bag and return its number of frames.

    ``init_box`` defaults to the first ground-truth row; ``groundtruth`` is [N, 4] xywh (rows that are not
    a visible target are left out). With ``compressed``, images are JPEG on /camera/image/compressed.
    """
    if not in_range(fps, positive=True):
        raise ValueError(f"fps={fps!r}: must be a finite number > 0")
    gt = None if groundtruth is None else np.asarray(groundtruth, np.float64)
    if init_box is None and gt is not None and len(gt) and valid_box(gt[0]):
        init_box = tuple(float(v) for v in gt[0])
    count = 0
    writer = BagWriter(path, storage)  # refuses a path that exists, so what the except below removes is ours
    try:
        with writer as bag:
            if prompt:
                bag.write(T.PROMPT, start_ns - 2_000_000, make_string(prompt))
            if init_box is not None:
                bag.write(T.ROI, start_ns - 1_000_000, box_to_roi(init_box))
            for i, frame in enumerate(frames):
                stamp = frame_stamp(i, fps, start_ns)
                header = make_header(stamp, frame_id)
                if compressed:
                    bag.write(T.COMPRESSED, stamp, rgb_to_compressed(frame, header, quality=jpeg_quality))
                else:
                    bag.write(T.IMAGE, stamp, rgb_to_image(frame, header))
                if gt is not None and i < len(gt) and valid_box(gt[i]):
                    bag.write(T.GROUNDTRUTH, stamp, make_detection(header, tuple(gt[i]), 1.0, prompt or "target",
                                                                   T.GROUNDTRUTH_ID))
                count += 1
    except BaseException:  # a frame that cannot be read, Ctrl-C: a bag of the first frames would look complete
        shutil.rmtree(writer.path, ignore_errors=True)
        raise
    return count
