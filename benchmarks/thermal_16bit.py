"""Tracking on simulated thermal mono16 frames per `scale_16bit`, against the same frames as mono8 grey.

    .venv/bin/python benchmarks/thermal_16bit.py [--sequences uav123_10fps_car14 ...] [--frames 150]
        [--scales full auto 7000,9040]

Each frame's grey levels g become counts 7000 + 8 g (a band of 2040 of the 65536, as a thermal core gives), go
through ``msg_adapters`` as a mono16 Image and are tracked with the shipped defaults from the first ground-truth
box. Real thermal footage is not here, so this measures the conversion, not thermal tracking. The sequences are
training ones (``../shared/data/tracking_train``); the script says so and exits when they are absent.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from mambatrack_ros.runtime_threads import add_threads_argument, apply_threads, prepare_environment

prepare_environment()  # before torch is imported, as the commands do
import cv2  # noqa: E402
import numpy as np  # noqa: E402

from mambatrack_ros.datasets.sequences import load_sequence  # noqa: E402
from mambatrack_ros.evaluation.metrics import score  # noqa: E402
from mambatrack_ros.tracking.options import TrackerConfig  # noqa: E402
from mambatrack_ros.tracking.tracker import Tracker  # noqa: E402
from msg_adapters import array_to_image, image_to_rgb, parse_scale_16bit  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tracking_train"
BAND_START, COUNTS_PER_LEVEL = 7000, 8


def _frame(grey: np.ndarray, scale: str) -> np.ndarray:
    if scale == "mono8":
        return image_to_rgb(array_to_image(grey, "mono8"))
    counts = BAND_START + grey.astype(np.uint16) * COUNTS_PER_LEVEL
    return image_to_rgb(array_to_image(counts, "mono16"), parse_scale_16bit(scale))


def _track(folder: Path, scale: str, frames: int) -> tuple[float, float, int, float, int]:
    """AUC, P@20px, median grey levels of the converted frames, conversion ms per frame, frames."""
    seq = load_sequence(folder)
    n = min(frames, len(seq))
    tracker = Tracker(TrackerConfig(device="cpu"))
    boxes, levels, convert_s = {}, [], 0.0
    for i in range(n):
        grey = cv2.cvtColor(seq.read_frame(i), cv2.COLOR_RGB2GRAY)
        t0 = time.perf_counter()
        frame = _frame(grey, scale)
        convert_s += time.perf_counter() - t0
        levels.append(len(np.unique(frame[..., 0])))
        result = tracker.initialize(frame, seq.init_box) if i == 0 else tracker.update(frame)
        boxes[i] = result.box if i == 0 or result.state.name == "TRACKING" else None
    scores = score(boxes, {i: tuple(float(v) for v in seq.gt[i]) for i in range(n)})
    return scores.auc, scores.precision, int(np.median(levels)), convert_s / n * 1e3, n


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequences", nargs="+",
                        default=["uav123_10fps_car14", "uav123_10fps_bike1", "uavdt_S0601"])
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--scales", nargs="+", default=["full", "auto", f"{BAND_START},{BAND_START + 255 * 8}"])
    add_threads_argument(parser)
    args = parser.parse_args()
    apply_threads(args.threads)
    folders = [DATA / name for name in args.sequences]
    if not all(folder.is_dir() for folder in folders):
        print(f"skipped: not all of {args.sequences} are in {DATA}")
        return 0
    for scale in args.scales:
        parse_scale_16bit(scale)  # a typo fails here, not after the first runs
    print("| sequence | frames | input | AUC | P@20px | grey levels (median) | conversion ms/frame |")
    print("|---|---|---|---|---|---|---|")
    for folder in folders:
        for scale in ["mono8", *args.scales]:
            auc, precision, levels, ms, n = _track(folder, scale, args.frames)
            label = "mono8 grey" if scale == "mono8" else f"mono16 {scale}"
            print(f"| {folder.name} | {n} | {label} | {auc:.3f} | {precision:.3f} | {levels} | {ms:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
