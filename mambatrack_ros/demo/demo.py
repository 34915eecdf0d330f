"""``mambatrack-demo`` (``make demo``): a synthetic night flight, played live to the node, recorded, scored.

1. Builds the demo bag (a seeded synthetic night flight with ground truth), or reuses it when the same
   settings made it before.
2. Starts the live node (``mambatrack_node`` in a child process, default tiny weights, ``use_sim_time``).
3. Plays the bag to it at the recorded rate with /clock, as ``ros2 bag play`` would, and records the
   node's outputs (/detections, /enhanced_image) with the ground truth, prompt and ROI.
4. Writes ``demo_out/``: ``output_bag/``, ``summary.txt`` / ``summary.json`` (frames, processing rate,
   end-to-end latency, AUC / P / P_norm against the ground truth), ``contact_sheet.png`` and, with
   ``--video``, ``annotated.mp4``.

The node is live: when it is slower than the camera it drops frames (newest wins), and the summary says
how many. ``mambatrack-replay`` is the synchronous, every-frame counterpart.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from mambatrack_ros import __version__
from mambatrack_ros.bag import topics as T
from mambatrack_ros.bag.convert import convert_synthetic
from mambatrack_ros.bag.io import BagError, BagReader
from mambatrack_ros.bag.progress import Progress
from mambatrack_ros.cli_args import checked, positive_float
from mambatrack_ros.demo.child import LoggedChild
from mambatrack_ros.demo.contact_sheet import SheetFrame, contact_sheet, save_png, write_video
from mambatrack_ros.evaluation.metrics import score
from mambatrack_ros.model.checkpoint import resolve_checkpoint
from mambatrack_ros.ros_env import local_dds_environment
from mambatrack_ros.runtime_threads import add_threads_argument
from mambatrack_ros.synthetic.night_flight import NightFlightConfig, NightFlightScene
from mambatrack_ros.tracking.options import OPTIONS, TrackerConfig, add_tracker_arguments, tracker_config_from

STAMP_FILE = "demo_bag.json"


def demo_bag(folder: Path, config: NightFlightConfig, seed: int) -> tuple[Path, bool]:
    """(bag path, reused) — the bag is rebuilt when the stamp of the settings that made it differs."""
    bag = folder / "bag"
    stamp = {"version": __version__, "seed": seed, "config": asdict(config)}
    stamp_path = folder / STAMP_FILE
    if bag.is_dir() and stamp_path.is_file() and json.loads(stamp_path.read_text()) == json.loads(json.dumps(stamp)):
        return bag, True
    if folder.exists():
        if not stamp_path.is_file():
            raise BagError(f"{folder} exists but was not made by mambatrack-demo; choose another --out")
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    convert_synthetic(bag, config, seed)
    stamp_path.write_text(json.dumps(stamp, indent=2) + "\n")
    return bag, False


def demo_checkpoint(name: str) -> str:
    """The weights to run: a preset name must resolve to a committed file, else a clear error (no silent fallback)."""
    path = resolve_checkpoint(name)
    if not path.is_file():
        raise BagError(f"checkpoint {name!r} not found at {path}: the demo runs the committed weights "
                       "(mambatrack_ros/weights/tiny.pt) or a file given with --checkpoint")
    return name


def node_parameters(tracker: TrackerConfig) -> dict[str, str]:
    """The node's ``-p name:=value`` for the checkpoint and every tracker option that is not the default."""
    return {name: str(value) for name, value in tracker.to_dict().items()
            if name == "checkpoint" or value != OPTIONS[name].default}


class NodeChild(LoggedChild):
    """``python -m mambatrack_ros.node`` with our remaps and parameters, its log in a file."""

    def __init__(self, log_path: Path, params: dict[str, str]) -> None:
        args = ["-m", "mambatrack_ros.node", "--ros-args", "-r", f"image:={T.IMAGE}"]
        for key, value in params.items():
            args += ["-p", f"{key}:={value}"]
        super().__init__(args, log_path)

    def wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while "mambatrack ready" not in self.log_text():
            if not self.running:
                raise BagError(f"the node exited ({self.proc.returncode}) before it was ready:\n"
                               f"{self.log_text()[-3000:]}")
            if time.monotonic() > deadline:
                raise BagError(f"the node was not ready after {timeout:.0f} s; see {self.log_path}")
            time.sleep(0.1)

    def stop(self, timeout: float = 20.0) -> int:
        return super().stop(timeout=timeout)


def run_live(bag: Path, out_bag: Path, rate: float, node: NodeChild, ready_timeout: float,
             drain_timeout: float) -> tuple[dict[int, int], float]:
    """Play ``bag`` to the node and record; returns (image stamp -> publish wall time ns, play seconds)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.serialization import deserialize_message
    from vision_msgs.msg import Detection2DArray

    from mambatrack_ros.bag.play import BagPlayer
    from mambatrack_ros.bag.record import BagRecorder
    from msg_adapters import message_stamp_ns

    context = rclpy.Context()
    rclpy.init(context=context)
    ros_node = Node("mambatrack_demo", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(ros_node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    seen: set[int] = set()
    published: dict[int, int] = {}

    def on_message(topic: str, _record_ns: int, raw: bytes) -> None:
        if topic == T.DETECTIONS:
            seen.add(message_stamp_ns(deserialize_message(raw, Detection2DArray)))

    reader = BagReader(bag)
    recorder = None
    try:
        recorder = BagRecorder(ros_node, out_bag, [T.DETECTIONS, T.ENHANCED, T.PROMPT, T.ROI, T.GROUNDTRUTH],
                               on_message=on_message)
        player = BagPlayer(ros_node, reader, rate=rate, topics=[T.PROMPT, T.ROI, T.IMAGE, T.GROUNDTRUTH],
                           lead_s=1.0)
        print("waiting for the node (loading torch and the weights) ...", flush=True)
        node.wait_ready(ready_timeout)
        missing = player.wait_for_subscribers(ready_timeout, [T.IMAGE, T.PROMPT, T.ROI])
        if missing:
            raise BagError(f"the node did not subscribe to {missing} within {ready_timeout:.0f} s")
        _wait(lambda: {T.DETECTIONS, T.ENHANCED, T.GROUNDTRUTH} <= set(recorder.subscribed), 30.0,
              "the recorder to subscribe to the node's outputs")
        bar = Progress(reader.counts[T.IMAGE], label="frames played")

        def on_publish(msg, wall_ns: int) -> None:
            if msg.topic == T.IMAGE:
                published[msg.stamp_ns] = wall_ns
                bar.update()

        stats = player.play(on_publish)
        bar.close()
        last = max(published)
        if not _wait(lambda: last in seen, drain_timeout, None):
            print(f"the node had not answered the last frame {drain_timeout:.0f} s after playback; stopping",
                  flush=True)
        time.sleep(0.3)  # the enhanced crop of the last frame follows its detections
    finally:
        executor.shutdown(timeout_sec=2.0)
        spinner.join(timeout=5.0)
        if recorder is not None:
            recorder.close()
        reader.close()
        ros_node.destroy_node()
        rclpy.try_shutdown(context=context)
    return published, stats.seconds


def _wait(predicate, timeout: float, what: str | None) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            if what is not None:
                raise BagError(f"timed out after {timeout:.0f} s waiting for {what}")
            return False
        time.sleep(0.05)
    return True


def collect(bag: Path, out_bag: Path, published: dict[int, int]) -> tuple[list[SheetFrame], dict]:
    """Frames with their truth and outputs, and the measured figures."""
    from msg_adapters import frame_of, message_stamp_ns
    from msg_adapters.detections import detection_to_track, detections_to_tracks

    boxes: dict[int, tuple | None] = {}
    scores: dict[int, float] = {}
    latency_ms: list[float] = []
    received: list[int] = []
    enhanced: dict[int, np.ndarray] = {}
    truth: dict[int, tuple] = {}
    with BagReader(out_bag) as r:
        for m in r.messages():
            msg = r.decode(m)
            if m.topic == T.DETECTIONS:
                stamp = message_stamp_ns(msg)
                tracks = detections_to_tracks(msg)
                boxes[stamp] = tracks[0].box if tracks else None
                if tracks:
                    scores[stamp] = tracks[0].score
                if stamp in published:
                    latency_ms.append((m.stamp_ns - published[stamp]) / 1e6)
                received.append(m.stamp_ns)
            elif m.topic == T.ENHANCED:
                enhanced[message_stamp_ns(msg)] = frame_of(msg)
    items: list[SheetFrame] = []
    with BagReader(bag) as r:
        for m in r.messages([T.GROUNDTRUTH]):
            det = r.decode(m)
            truth[message_stamp_ns(det)] = detection_to_track(det).box
        for i, m in enumerate(r.messages([T.IMAGE])):
            image = r.decode(m)
            stamp = message_stamp_ns(image)
            items.append(SheetFrame(i, frame_of(image), truth.get(stamp), boxes.get(stamp), scores.get(stamp),
                                    enhanced.get(stamp), stamp in boxes))
    processed = {s: b for s, b in boxes.items() if s in published}
    ope = score(processed, truth)
    span_s = (max(received) - min(published.values())) / 1e9 if received and published else 0.0
    lat = np.asarray(latency_ms) if latency_ms else None
    figures = {
        "frames_in_bag": len(items), "frames_published": len(published), "frames_processed": len(processed),
        "frames_dropped": len(published) - len(processed),
        "frames_with_a_box": sum(b is not None for b in processed.values()),
        "processing_rate_hz": len(processed) / span_s if span_s > 0 else 0.0,
        "latency_ms": None if lat is None else {
            "mean": float(lat.mean()), "p50": float(np.percentile(lat, 50)), "p95": float(np.percentile(lat, 95)),
            "max": float(lat.max())},
        "enhanced_crops": len(enhanced),
        "scores": None if ope is None else ope.to_dict(curves=False),
    }
    return items, figures


def summary_lines(figures: dict, checkpoint: str, fps: float, rate: float, prompt: str,
                  seconds: float) -> list[str]:
    f = figures
    lines = [f"mambatrack demo: synthetic night flight, {f['frames_in_bag']} frames at {fps:g} fps, played at "
             f"rate {rate:g}; prompt {prompt!r}",
             f"weights: {checkpoint}",
             f"node processed {f['frames_processed']}/{f['frames_published']} frames "
             f"({f['frames_dropped']} dropped: newest wins), {f['processing_rate_hz']:.1f} frames/s, "
             f"{f['frames_with_a_box']} with a target box"]
    if f["latency_ms"]:
        lat = f["latency_ms"]
        lines.append(f"end-to-end latency (image published -> detections received): mean {lat['mean']:.0f} ms, "
                     f"p50 {lat['p50']:.0f} ms, p95 {lat['p95']:.0f} ms, max {lat['max']:.0f} ms")
    if f["scores"]:
        s = f["scores"]
        lines.append(f"vs ground truth on the processed frames: AUC {s['auc']:.3f}, P {s['precision']:.3f}, "
                     f"P_norm {s['norm_precision']:.3f}")
    lines.append(f"demo took {seconds:.0f} s")
    return lines


_FRAMES = checked(int, lambda v: v >= 2, "at least 2 frames (the first is the start box)", "frames")
"""The first frame is the given box, scored perfect by construction: a score needs a second frame."""


def build_parser() -> argparse.ArgumentParser:
    d = NightFlightConfig()
    p = argparse.ArgumentParser(prog="mambatrack-demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default demo_out)")
    p.add_argument("--seed", type=int, default=7, help="which synthetic flight (default 7)")
    p.add_argument("--frames", type=_FRAMES, default=100, help="frames of the flight, at least 2 (default 100)")
    p.add_argument("--fps", type=positive_float, default=10.0, help="camera rate of the flight (default 10)")
    p.add_argument("--target", choices=("vehicle", "person", "random"), default="vehicle")
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--rate", type=positive_float, default=1.0, help="playback speed factor (default 1: real time)")
    tracker = p.add_argument_group("tracker (the node's parameters)")
    add_tracker_arguments(tracker)
    add_threads_argument(tracker)
    p.add_argument("--video", action="store_true", help="also write annotated.mp4")
    p.add_argument("--ready-timeout", type=positive_float, default=120.0,
                   help="seconds to wait for the node to start")
    p.add_argument("--drain-timeout", type=positive_float, default=30.0,
                   help="seconds to wait after playback for the node's last answer")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    t0 = time.monotonic()
    warning = local_dds_environment()
    if warning:
        print(f"mambatrack-demo: warning: {warning}", file=sys.stderr)
    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
        config = NightFlightConfig(width=args.width, height=args.height, num_frames=args.frames, fps=args.fps,
                                   target=args.target)
        bag, reused = demo_bag(out / f"night_flight_seed{args.seed}", config, args.seed)
        print(f"{'reusing' if reused else 'generated'} the demo bag {bag}", flush=True)
        tracker = tracker_config_from(args)
        checkpoint = demo_checkpoint(tracker.checkpoint)
        out_bag = out / "output_bag"
        if out_bag.exists():
            shutil.rmtree(out_bag)
        node = NodeChild(out / "node.log", {**node_parameters(tracker), "image_reliability": "reliable",
                                            "use_sim_time": "true", "threads": str(args.threads)})
        try:
            published, play_s = run_live(bag, out_bag, args.rate, node, args.ready_timeout, args.drain_timeout)
        finally:
            node.stop()
        items, figures = collect(bag, out_bag, published)
    except (BagError, ValueError, OSError) as err:
        print(f"mambatrack-demo: error: {err}", file=sys.stderr)
        return 1
    scene = NightFlightScene(config, args.seed)  # geometry only: which frames have the target occluded
    occluded = [v < 0.5 for v in scene.visibility]
    lines = summary_lines(figures, checkpoint, args.fps, args.rate, scene.prompt, time.monotonic() - t0)
    figures.update({"weights": checkpoint, "prompt": scene.prompt, "seed": args.seed,
                    "fps": args.fps, "rate": args.rate, "play_seconds": play_s})
    sheet = contact_sheet(items, args.fps, lines[:-1], occluded=occluded)
    paths = [save_png(out / "contact_sheet.png", sheet)]
    if args.video:
        paths.append(write_video(out / "annotated.mp4", items, args.fps))
    lines[-1] = f"demo took {time.monotonic() - t0:.0f} s"
    figures["demo_seconds"] = time.monotonic() - t0
    (out / "summary.txt").write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(figures, indent=2) + "\n")
    print("\n".join(lines))
    print("wrote " + ", ".join(str(p) for p in [out_bag, out / "summary.txt", out / "summary.json", *paths]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
