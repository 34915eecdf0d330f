"""``mambatrack-replay BAG``: run the tracker over a bag synchronously and write an output bag.

Every image is processed, in record order, by the same `TrackingPipeline` the live node runs, so the
outputs are the node's outputs without its timing: no frame is dropped, and the same bag on the same
machine gives the same boxes (``ros2 bag play`` cannot promise that, rosbag2#1254). The output bag has the
input topics and /detections (plus /enhanced_image, /debug_image when asked), each output at its image's
record time. With ground truth in the bag, the OPE scores (AUC, P, P_norm) are printed.

One pass over the bag: images are read as zero-copy views of their CDR bytes (as the node reads them), the
ground truth is gathered on the way, and the time of each stage (read, decode, crop, enhance, network,
post, outputs, write) is summed so the summary can say where a frame's time goes.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from itertools import groupby
from pathlib import Path

import numpy as np

from mambatrack_ros.bag import topics as T
from mambatrack_ros.bag.io import BagError, BagMessage, BagReader, BagThread
from mambatrack_ros.bag.progress import Progress
from mambatrack_ros.cli_args import argument_type, positive_int
from mambatrack_ros.evaluation.metrics import OPEScores, score
from mambatrack_ros.pipeline import InputError, TrackingPipeline
from mambatrack_ros.runtime_threads import add_threads_argument, apply_threads
from mambatrack_ros.tracking.options import TrackerConfig, add_tracker_arguments, tracker_config_from
from mambatrack_ros.tracking.state import TrackState
from mambatrack_ros.types import Box
from msg_adapters import (
    ImageFormatError,
    MessageFieldError,
    message_stamp_ns,
    parse_scale_16bit,
    roi_to_box,
    string_text,
)
from msg_adapters.cdr import compressed_from_cdr, image_from_cdr
from msg_adapters.detections import detection_to_track, detections_to_tracks

log = logging.getLogger(__name__)

WRITE_QUEUE = 32
"""Messages the bag thread may lag behind the tracker (about a second of 30 Hz frames and their outputs)."""

STAGES = ("read", "decode", "crop", "enhance", "network", "post", "outputs", "write")
"""Per-frame stages the summary times: bag read (all topics), image decode, the tracker's four, messages
built from the result, bag write (handing the copied input topics and the outputs to the bag thread, which
writes them while the next frame is tracked; the summary's total includes the wait for its last writes)."""


@dataclass
class ReplaySummary:
    """What a replay did: counts, per-frame processing times (ms) and, with ground truth, the scores."""

    bag: str
    output: str | None
    image_topic: str
    prompt: str
    frames: int = 0
    starts: int = 0
    """Frames that (re)started a track from a ROI or the ground truth."""
    tracked: int = 0
    lost: int = 0
    enhanced: int = 0
    rejected: int = 0
    duplicate_stamps: int = 0
    matched_groundtruth: int = 0
    """Ground-truth boxes stamped as a processed image: the ones scored."""
    seconds: float = 0.0
    frame_ms: list[float] = field(default_factory=list, repr=False)
    boxes: dict[int, Box | None] = field(default_factory=dict, repr=False)
    """Header stamp of each image -> reported box (None while lost or not started)."""
    groundtruth: dict[int, Box] = field(default_factory=dict, repr=False)
    scores: OPEScores | None = None
    stage_ms: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0), repr=False)
    """Milliseconds spent in each of STAGES over the whole replay."""

    @property
    def rate_hz(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def latency(self) -> dict[str, float]:
        if not self.frame_ms:
            return {}
        ms = np.asarray(self.frame_ms)
        return {"mean_ms": float(ms.mean()), "p50_ms": float(np.percentile(ms, 50)),
                "p95_ms": float(np.percentile(ms, 95)), "max_ms": float(ms.max())}

    def stage_means(self) -> dict[str, float]:
        """Mean milliseconds per processed frame of each stage."""
        return {k: v / self.frames for k, v in self.stage_ms.items()} if self.frames else {}

    def to_dict(self) -> dict:
        skip = ("frame_ms", "boxes", "groundtruth", "scores", "stage_ms")
        out = {k: v for k, v in asdict(self).items() if k not in skip}
        out["rate_hz"] = self.rate_hz
        out["frame_time"] = self.latency()
        out["stage_ms_per_frame"] = self.stage_means()
        out["scores"] = None if self.scores is None else self.scores.to_dict(curves=False)
        return out

    def failure(self) -> str | None:
        """Why this replay did not track anything, or None: a replay that tracked nothing must not pass."""
        if not self.frames:
            return f"no image of {self.image_topic} could be decoded ({self.rejected} rejected)"
        if not self.starts and self.groundtruth and not self.matched_groundtruth:
            return (f"nothing was tracked in {self.frames} frames: no start box, since the bag has no ROI and no "
                    f"ground-truth box carries an image's header stamp; give one with --roi x,y,w,h")
        if not self.starts:
            return (f"nothing was tracked in {self.frames} frames: the start box never fit an image "
                    "(see the warning above); give one inside the image with --roi x,y,w,h")
        return None

    def text(self) -> str:
        lines = [f"replayed {self.frames} frames of {self.image_topic} from {self.bag} in {self.seconds:.1f} s "
                 f"({self.rate_hz:.1f} frames/s)",
                 f"  tracked {self.tracked}, lost {self.lost}, enhancer on {self.enhanced}, "
                 f"rejected {self.rejected}; prompt {self.prompt!r}"]
        lat = self.latency()
        if lat:
            lines.append(f"  per-frame time: mean {lat['mean_ms']:.1f} ms, p95 {lat['p95_ms']:.1f} ms, "
                         f"max {lat['max_ms']:.1f} ms")
            stages = ", ".join(f"{k} {v:.1f}" for k, v in self.stage_means().items())
            lines.append(f"  per-frame stages (mean ms): {stages}")
        if self.scores is not None:
            s = self.scores
            lines.append(f"  vs ground truth ({s.num_frames} frames): AUC {s.auc:.3f}, P {s.precision:.3f}, "
                         f"P_norm {s.norm_precision:.3f} (P_norm@0.2 {s.norm_precision_at_020:.3f})")
        if self.output:
            lines.append(f"  output bag: {self.output}")
        return "\n".join(lines)


def choose_image_topic(reader: BagReader, requested: str | None = None) -> str:
    """The requested image topic, else the bag's only image topic, else the standard one; BagError
    listing the bag's topics when there is none or the choice is ambiguous.
    """
    if requested:
        reader.require(requested, T.IMAGE_TYPES)
        return requested
    found = sorted(t for t, ty in reader.topics.items() if ty in T.IMAGE_TYPES)
    if len(found) == 1:
        return found[0]
    for standard in (T.IMAGE, T.COMPRESSED):
        if standard in found:
            return standard
    if not found:
        raise BagError(f"bag {reader.path} has no image topic (sensor_msgs/msg/Image or CompressedImage); "
                       f"it has: {reader.describe()}")
    raise BagError(f"bag {reader.path} has several image topics {found}; choose one with --image-topic")


def _optional_topic(reader: BagReader, requested: str | None, default: str, msgtype: str) -> str | None:
    """An explicitly requested topic must exist; the default is used only when present."""
    if requested:
        reader.require(requested, (msgtype,))
        return requested
    return default if reader.topics.get(default) == msgtype else None


def replay(bag: str | Path, output: str | Path | None, tracker_config: TrackerConfig, *,
           image_topic: str | None = None, prompt_topic: str | None = None, prompt: str | None = None,
           roi_topic: str | None = None, roi: Box | None = None, groundtruth_topic: str | None = None,
           want_enhanced: bool = False, want_debug: bool = False, storage: str = "mcap",
           max_frames: int | None = None, progress: bool = True, copy_images: bool = True,
           scale_16bit: tuple[int, int] | None = None,
           on_frame: Callable[[int, object], None] | None = None) -> ReplaySummary:
    """Replay ``bag`` through a fresh pipeline; write ``output`` unless it is None.

    ``prompt`` / ``roi`` replace the bag's prompt / ROI topics. Without any initial box, the first
    ground-truth box starts the track. ``on_frame(stamp_ns, PipelineOutput)`` sees every frame.
    ``copy_images=False`` leaves the input image topic out of the output bag (the other input topics and
    the outputs stay): copying a 1280x720 rgb8 frame into an mcap bag costs several milliseconds.
    ``scale_16bit``: how 16-bit images become 8-bit (`msg_adapters.parse_scale_16bit`; None = per frame).
    """
    with BagReader(bag) as reader:
        img_topic = choose_image_topic(reader, image_topic)
        if reader.counts[img_topic] == 0:
            raise BagError(f"bag {reader.path}: the image topic {img_topic} has no messages; it has: "
                           f"{reader.describe()}")
        p_topic = None if prompt is not None else _optional_topic(reader, prompt_topic, T.PROMPT, T.STRING_TYPE)
        r_topic = None if roi is not None else _optional_topic(reader, roi_topic, T.ROI, T.ROI_TYPE)
        if r_topic is not None and reader.counts[r_topic] == 0:  # declared, never written (a record cut short)
            log.warning("ROI topic %s has no messages: the start box comes from the ground truth or --roi", r_topic)
            r_topic = None
        g_topic = _optional_topic(reader, groundtruth_topic, T.GROUNDTRUTH, T.DETECTION_TYPE)
        if roi is None and r_topic is None and g_topic is None:
            raise BagError(f"bag {reader.path} has no initial box: no {T.ROI} (RegionOfInterest) and no "
                           f"{T.GROUNDTRUTH} topic; give one with --roi x,y,w,h")
        if output is not None and Path(output).exists():
            raise BagError(f"output bag {output} already exists; choose another with -o or remove it")
        pipeline = TrackingPipeline(tracker_config, initial_box=roi, prompt=prompt or "", scale_16bit=scale_16bit)
        summary = ReplaySummary(str(reader.path), None if output is None else str(output), img_topic,
                                prompt or "")
        writer = None if output is None else BagThread(output, storage, strict=True, max_queue=WRITE_QUEUE)
        wanted = [t for t in (img_topic, p_topic, r_topic, g_topic) if t]
        stages = summary.stage_ms
        total = reader.counts[img_topic] if max_frames is None else min(max_frames, reader.counts[img_topic])
        bar = Progress(total, enabled=progress)
        started = roi is not None or r_topic is not None
        t_start = time.perf_counter()
        try:
            if writer is not None:
                for topic in reader.topics:
                    if topic in (T.DETECTIONS, T.ENHANCED, T.DEBUG):
                        log.warning("input topic %s is not copied: the output writes its own %s", topic, topic)
                        continue
                    if topic == img_topic and not copy_images:
                        continue
                    writer.add_topic(topic, reader.topics[topic], like=reader.connection(topic))
            copied = list(reader.topics) if writer is not None else wanted
            # Messages recorded at the same instant: commands (prompt, ROI) and ground truth before the image
            # they belong to.
            for _, same_time in groupby(_timed(reader.messages(copied), stages), key=lambda m: m.stamp_ns):
                batch = list(same_time)
                if writer is not None:
                    t_write = time.perf_counter()
                    for msg in batch:
                        if msg.topic in writer.topics:
                            writer.write_raw(msg.topic, msg.stamp_ns, msg.raw)
                    stages["write"] += (time.perf_counter() - t_write) * 1e3
                for msg in sorted(batch, key=lambda m: m.topic == img_topic):
                    if msg.topic == p_topic:
                        _apply_prompt(pipeline, string_text(reader.decode(msg)), summary)
                    elif msg.topic == r_topic:
                        _apply_roi(pipeline, reader.decode(msg))
                    elif msg.topic == g_topic:
                        det = reader.decode(msg)
                        summary.groundtruth[message_stamp_ns(det)] = detection_to_track(det).box
                    elif msg.topic == img_topic and (max_frames is None or summary.frames < max_frames):
                        image = _image_view(msg, summary)
                        if image is None:
                            continue
                        if not started:  # no ROI given: start from the first frame whose ground truth came
                            started = _start_from_groundtruth(pipeline, summary.groundtruth, image)
                        _process(pipeline, image, msg.stamp_ns, writer, summary, want_enhanced, want_debug,
                                 on_frame)
                        bar.update()
                if max_frames is not None and summary.frames >= max_frames:
                    break
        finally:
            bar.close()
            if writer is not None:
                writer.close()
        summary.seconds = time.perf_counter() - t_start
    summary.matched_groundtruth = len(summary.groundtruth.keys() & summary.boxes.keys())
    last = max(summary.boxes, default=0)  # ground truth past the last image (--max-frames) is not a mismatch
    unmatched = sum(stamp <= last for stamp in summary.groundtruth) - summary.matched_groundtruth
    if unmatched:
        log.warning("%d ground-truth boxes on %s carry no image's header stamp (ground truth is matched to images "
                    "by stamp), so they are not scored; %d are", unmatched, g_topic, summary.matched_groundtruth)
    summary.scores = score(summary.boxes, summary.groundtruth)
    return summary


def _apply_prompt(pipeline: TrackingPipeline, text: str, summary: ReplaySummary) -> None:
    try:
        if pipeline.on_prompt(text):
            summary.prompt = pipeline.prompt
    except InputError as err:
        log.warning("prompt topic: %s", err)


def _apply_roi(pipeline: TrackingPipeline, msg: object) -> None:
    try:
        pipeline.on_roi(roi_to_box(msg))
    except (MessageFieldError, InputError) as err:
        log.warning("ROI topic: %s; the track goes on unchanged", err)


def _timed(messages: Iterable[BagMessage], stages: dict[str, float]) -> Iterator[BagMessage]:
    """``messages``, adding the time spent reading each one to ``stages["read"]``."""
    it = iter(messages)
    while True:
        t0 = time.perf_counter()
        msg = next(it, None)
        stages["read"] += (time.perf_counter() - t0) * 1e3
        if msg is None:
            return
        yield msg


def _image_view(msg: BagMessage, summary: ReplaySummary) -> object | None:
    """A zero-copy view of a bag image (the node reads its frames the same way); None, counted and
    warned about, when its bytes are truncated or its stamp cannot be one.
    """
    t0 = time.perf_counter()
    try:
        view = (image_from_cdr if msg.msgtype == T.IMAGE_TYPE else compressed_from_cdr)(msg.raw)
    except MessageFieldError as err:  # ImageFormatError, or a header stamp out of range
        _reject(summary, f"image recorded at {msg.stamp_ns} ns", err)
        return None
    summary.stage_ms["decode"] += (time.perf_counter() - t0) * 1e3
    return view


def _reject(summary: ReplaySummary, what: str, err: MessageFieldError) -> None:
    summary.rejected += 1
    log.warning("%s ignored: %s", what, err)


def _start_from_groundtruth(pipeline: TrackingPipeline, groundtruth: dict[int, Box], image: object) -> bool:
    box = groundtruth.get(message_stamp_ns(image))
    if box is None:
        return False
    log.info("no ROI in the bag: starting from the ground truth %s", tuple(round(v, 1) for v in box))
    pipeline.on_roi(box)
    return True


def _process(pipeline: TrackingPipeline, image: object, record_ns: int, writer: BagThread | None,
             summary: ReplaySummary, want_enhanced: bool, want_debug: bool,
             on_frame: Callable[[int, object], None] | None) -> None:
    stamp = message_stamp_ns(image)
    try:
        out = pipeline.process(image, want_enhanced=want_enhanced, want_debug=want_debug)
    except ImageFormatError as err:
        _reject(summary, f"image at {stamp} ns", err)
        return
    summary.frames += 1
    summary.starts += out.started
    summary.frame_ms.append(sum(out.timings_ms.values()))
    stages = summary.stage_ms
    stages["decode"] += out.timings_ms["decode"]
    stages["outputs"] += out.timings_ms["outputs"]
    if out.result is not None:
        for stage in ("crop", "enhance", "network", "post"):
            stages[stage] += out.result.timings_ms[stage]
    tracks = detections_to_tracks(out.detections)
    if stamp in summary.boxes:
        summary.duplicate_stamps += 1
        if summary.duplicate_stamps == 1:
            log.warning("two images carry the header stamp %d ns: scores match boxes to ground truth by stamp, "
                        "so they will be wrong for this bag", stamp)
    summary.boxes[stamp] = tracks[0].box if tracks else None
    result = out.result
    if result is not None:
        summary.tracked += result.state is TrackState.TRACKING
        summary.lost += result.state.is_lost
        summary.enhanced += bool(result.enhanced)
    if writer is not None:
        t0 = time.perf_counter()
        writer.write(T.DETECTIONS, record_ns, out.detections)
        if out.enhanced is not None:
            writer.write(T.ENHANCED, record_ns, out.enhanced)
        if out.debug is not None:
            writer.write(T.DEBUG, record_ns, out.debug)
        stages["write"] += (time.perf_counter() - t0) * 1e3
    if on_frame is not None:
        on_frame(stamp, out)


def parse_box(text: str) -> Box:
    """``x,y,w,h`` (commas or spaces) to a box; argparse reports the ValueError text."""
    parts = text.replace(",", " ").split()
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(f"expected x,y,w,h, got {text!r}")
    try:
        return tuple(float(p) for p in parts)  # type: ignore[return-value]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected four numbers x,y,w,h, got {text!r}") from None


def default_output(bag: Path) -> Path:
    stem = bag.stem if bag.is_file() else bag.name
    return bag.parent / f"{stem}_replay"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mambatrack-replay", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("bag", type=Path, help="rosbag2 folder, or a .mcap / .db3 file")
    p.add_argument("-o", "--output", type=Path, help="output bag (default: <bag>_replay next to the input)")
    p.add_argument("--no-output", action="store_true", help="write no bag, only the summary")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="output bag storage")
    p.add_argument("--image-topic", help="Image or CompressedImage topic (default: found in the bag)")
    p.add_argument("--prompt-topic", help=f"std_msgs/String prompt topic (default: {T.PROMPT} if present)")
    p.add_argument("--prompt", help="prompt text; replaces the bag's prompt topic ('' = no description: the "
                   "generic prompt training uses)")
    p.add_argument("--roi-topic", help=f"RegionOfInterest topic (default: {T.ROI} if present)")
    p.add_argument("--roi", type=parse_box, help="initial box x,y,w,h on the first frame; replaces the ROI topic")
    p.add_argument("--groundtruth-topic", help=f"Detection2D ground truth (default: {T.GROUNDTRUTH} if present)")
    p.add_argument("--enhanced", action="store_true", help=f"also write the enhanced search crops ({T.ENHANCED})")
    p.add_argument("--debug-image", action="store_true", help=f"also write the annotated frames ({T.DEBUG})")
    p.add_argument("--no-images", action="store_true", help="leave the input images out of the output bag "
                   "(the other input topics and the outputs stay; much less to write for large frames)")
    p.add_argument("--scale-16bit", type=argument_type(parse_scale_16bit, "scale_16bit"), default="auto",
                   help="how 16-bit images (mono16, rgb16, 16-bit PNG; thermal cameras) become 8-bit: auto (each "
                   "frame between its 1st and 99th percentile), full (0-65535) or LO,HI (a fixed range of counts)")
    p.add_argument("--max-frames", type=positive_int, help="stop after this many frames")
    p.add_argument("--summary-json", type=Path, help="also write the summary as JSON here")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    tracker = p.add_argument_group("tracker")
    add_tracker_arguments(tracker)
    add_threads_argument(tracker)
    return p


def _check_writable(path: Path | None) -> None:
    """Before the replay, not after it: a summary path that cannot be written would waste the whole run."""
    if path is not None and (path.is_dir() or not path.parent.is_dir()):
        raise ValueError(f"--summary-json {path}: " + ("is a folder" if path.is_dir() else
                                                       f"no folder {path.parent} to write it in"))


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    output = None if args.no_output else (args.output or default_output(args.bag))
    try:
        _check_writable(args.summary_json)
        apply_threads(args.threads)
        summary = replay(args.bag, output, tracker_config_from(args), image_topic=args.image_topic,
                         prompt_topic=args.prompt_topic, prompt=args.prompt, roi_topic=args.roi_topic,
                         roi=args.roi, groundtruth_topic=args.groundtruth_topic, want_enhanced=args.enhanced,
                         want_debug=args.debug_image, storage=args.storage, max_frames=args.max_frames,
                         copy_images=not args.no_images, scale_16bit=args.scale_16bit,
                         progress=not args.quiet)
    except (BagError, ValueError, OSError, RuntimeError) as err:  # RuntimeError: a bad checkpoint, CUDA absent
        print(f"mambatrack-replay: error: {err}", file=sys.stderr)
        return 1
    print(summary.text())
    if args.summary_json:
        args.summary_json.write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
    failure = summary.failure()
    if failure is not None:
        print(f"mambatrack-replay: error: {failure}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
