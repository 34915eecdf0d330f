"""``mambatrack-convert``: make a tracking bag from a video, an image sequence folder, or a synthetic flight.

    mambatrack-convert SEQUENCE_FOLDER -o BAG     # OTB / UAV123 layout: img/ + groundtruth_rect.txt
    mambatrack-convert FRAMES_FOLDER -o BAG --roi x,y,w,h   # frames alone (in img/ or the folder itself)
    mambatrack-convert VIDEO.mp4 -o BAG --roi x,y,w,h [--groundtruth FILE]
    mambatrack-convert synth --seed 7 -o BAG      # a synthetic night flight with exact ground truth

The bag has /camera/image (or /camera/image/compressed with --compressed), /prompt, /init_roi (the
first-frame box) and /groundtruth (one vision_msgs/Detection2D per frame with its image's stamp), ready
for ``mambatrack-replay`` and ``mambatrack-play``. ``--darken SEED`` turns a daylight sequence into a
seeded night rendering (``mambatrack_ros.datasets.darken``) while keeping its ground truth.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from mambatrack_ros.bag.io import BagError
from mambatrack_ros.bag.replay import parse_box
from mambatrack_ros.bag.tracking_bag import valid_box, write_tracking_bag
from mambatrack_ros.cli_args import positive_float, positive_int
from mambatrack_ros.datasets.darken import SequenceDarkener
from mambatrack_ros.datasets.sequences import (
    LayoutError,
    frame_files,
    ground_truth_file,
    load_sequence,
    read_boxes,
)
from mambatrack_ros.datasets.sequences import Sequence as DatasetSequence
from mambatrack_ros.synthetic.night_flight import NightFlightConfig, NightFlightScene


def video_frames(path: Path, limit: int | None = None) -> Iterator[np.ndarray]:
    """RGB frames of a video file, decoded lazily so long videos need no memory."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise BagError(f"video {path}: OpenCV cannot open it")
    try:
        count = 0
        while limit is None or count < limit:
            ok, bgr = cap.read()
            if not ok:
                break
            count += 1
            yield np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        if count == 0:
            raise BagError(f"video {path}: no frame could be decoded")
    finally:
        cap.release()


def video_fps(path: Path) -> float:
    cap = cv2.VideoCapture(str(path))
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    finally:
        cap.release()
    return fps if fps > 0 else 30.0


def convert_folder(folder: Path, output: Path, *, fps: float = 30.0, prompt: str | None = None,
                   roi: tuple | None = None, max_frames: int | None = None, darken_seed: int | None = None,
                   storage: str = "mcap", compressed: bool = False) -> int:
    """An OTB / UAV123 / MMOT-style sequence folder to a bag, or with ``roi`` a folder of frames alone; returns the
    number of frames written.
    """
    try:
        if roi is not None and ground_truth_file(folder) is None:  # the user's own frames: the ROI is all there is
            seq = DatasetSequence(folder.name, frame_files(folder), np.array([roi], dtype=np.float64))
        else:
            seq = load_sequence(folder)
    except LayoutError as err:
        raise BagError(f"sequence folder {folder}: {err}") from None
    if roi is None:
        _check_first_box(seq.gt[0], f"sequence folder {folder}")
    n = len(seq) if max_frames is None else min(max_frames, len(seq))
    darkener = None if darken_seed is None else SequenceDarkener(darken_seed)

    def frames() -> Iterator[np.ndarray]:
        for i in range(n):
            frame = seq.read_frame(i)
            yield frame if darkener is None else darkener(frame, i)

    gt = seq.gt[:n] if seq.has_full_gt else None
    return write_tracking_bag(output, frames(), fps, prompt=seq.language if prompt is None else prompt,
                              init_box=roi if roi is not None else seq.init_box, groundtruth=gt,
                              storage=storage, compressed=compressed)


def convert_video(video: Path, output: Path, *, fps: float | None = None, prompt: str = "",
                  roi: tuple | None = None, groundtruth: Path | None = None, max_frames: int | None = None,
                  darken_seed: int | None = None, storage: str = "mcap", compressed: bool = False) -> int:
    """A video file (with an optional groundtruth_rect-style file) to a bag."""
    gt = read_boxes(groundtruth) if groundtruth is not None else None
    if roi is None and gt is None:
        raise BagError(f"video {video}: give the first-frame box with --roi x,y,w,h or --groundtruth FILE")
    if roi is None:
        _check_first_box(gt[0], f"{groundtruth}, line 1")
    darkener = None if darken_seed is None else SequenceDarkener(darken_seed)
    frames = video_frames(video, max_frames)
    if gt is not None:
        frames = _one_row_each(frames, gt, f"video {video}", groundtruth, cut=max_frames is not None)
    if darkener is not None:
        frames = (darkener(f, i) for i, f in enumerate(frames))
    return write_tracking_bag(output, frames, fps or video_fps(video), prompt=prompt, init_box=roi,
                              groundtruth=gt, storage=storage, compressed=compressed)


def _check_first_box(row: np.ndarray, where: str) -> None:
    if not valid_box(row):
        raise BagError(f"{where}: the first ground-truth box {tuple(float(v) for v in row)} is not a visible target, "
                       "and a track starts from it; give the first-frame box with --roi x,y,w,h")


def _one_row_each(frames: Iterator[np.ndarray], gt: np.ndarray, what: str, path: Path,
                  cut: bool) -> Iterator[np.ndarray]:
    """The frames, checked to have one ground-truth row each, as a sequence folder's are: a file for another
    video, or one missing rows, would score the wrong boxes. With ``cut`` (--max-frames) the file may be longer.
    """
    count = 0
    for count, frame in enumerate(frames, 1):
        if count > len(gt):
            raise BagError(f"{what} has more frames than the {len(gt)} rows of {path}")
        yield frame
    if count < len(gt) and not cut:
        raise BagError(f"{what} has {count} frames but {path} has {len(gt)} rows")


def convert_synthetic(output: Path, config: NightFlightConfig, seed: int, *, prompt: str | None = None,
                      storage: str = "mcap", compressed: bool = False) -> int:
    """A synthetic night flight to a bag, rendered frame by frame (memory stays at one frame)."""
    scene = NightFlightScene(config, seed)
    frames = (scene.render(i) for i in range(len(scene)))
    return write_tracking_bag(output, frames, config.fps, prompt=scene.prompt if prompt is None else prompt,
                              groundtruth=scene.boxes, storage=storage, compressed=compressed)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mambatrack-convert", description=__doc__.split("\n\n")[0],
                                epilog="examples:\n" + __doc__.split("\n\n")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", help="a sequence folder, a video file, or 'synth'")
    p.add_argument("-o", "--output", type=Path, required=True, help="bag folder to create")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    p.add_argument("--compressed", action="store_true", help="JPEG images on /camera/image/compressed")
    p.add_argument("--prompt", help="language prompt (default: the sequence's language.txt, or the "
                                    "synthetic target's description)")
    p.add_argument("--roi", type=parse_box, help="first-frame box x,y,w,h (default: first ground-truth row)")
    p.add_argument("--fps", type=positive_float, help="frame rate of the bag (default: the video's, else 30)")
    p.add_argument("--max-frames", type=positive_int, help="convert at most this many frames (not with synth)")
    p.add_argument("--groundtruth", type=Path, help="video only: per-frame x,y,w,h file")
    p.add_argument("--darken", type=int, metavar="SEED", help="render a daylight sequence as night (seeded)")
    s = p.add_argument_group("synth")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--frames", type=int, default=NightFlightConfig.num_frames)
    s.add_argument("--width", type=int, default=NightFlightConfig.width)
    s.add_argument("--height", type=int, default=NightFlightConfig.height)
    s.add_argument("--target", choices=("random", "vehicle", "person"), default="random")
    s.add_argument("--distractors", type=int, default=NightFlightConfig.num_distractors)
    s.add_argument("--no-occlusion", action="store_true")
    return p


_NOT_FOR = {"synth": ("roi", "max_frames", "groundtruth", "darken"), "folder": ("groundtruth",)}
"""Options a source kind has no use for: given there, they are an error rather than silently ignored."""


def _refuse_unused(args: argparse.Namespace, kind: str) -> None:
    unused = [name for name in _NOT_FOR.get(kind, ()) if getattr(args, name) is not None]
    if unused:
        flags = ", ".join("--" + name.replace("_", "-") for name in unused)
        raise BagError(f"{flags}: not used with a {kind} source")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    common = {"storage": args.storage, "compressed": args.compressed}
    try:
        _refuse_unused(args, "synth" if args.source == "synth" else "folder" if Path(args.source).is_dir() else "video")
        if args.source == "synth":
            config = NightFlightConfig(width=args.width, height=args.height, num_frames=args.frames,
                                       fps=args.fps or NightFlightConfig.fps, target=args.target,
                                       num_distractors=args.distractors, occlusion=not args.no_occlusion)
            n = convert_synthetic(args.output, config, args.seed, prompt=args.prompt, **common)
        else:
            source = Path(args.source)
            if source.is_dir():
                n = convert_folder(source, args.output, fps=args.fps or 30.0, prompt=args.prompt, roi=args.roi,
                                   max_frames=args.max_frames, darken_seed=args.darken, **common)
            elif source.is_file():
                n = convert_video(source, args.output, fps=args.fps, prompt=args.prompt or "", roi=args.roi,
                                  groundtruth=args.groundtruth, max_frames=args.max_frames,
                                  darken_seed=args.darken, **common)
            else:
                raise BagError(f"{source}: no such folder or video file (or use 'synth')")
    except (BagError, ValueError, OSError) as err:
        print(f"mambatrack-convert: error: {err}" + ("" if args.output.exists() else " (no bag written)"),
              file=sys.stderr)
        return 1
    print(f"wrote {n} frames to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
