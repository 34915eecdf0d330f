"""Soak: the live node fed a 30 Hz 1280x720 camera for a long time, with prompt changes and re-inits.

    .venv/bin/python benchmarks/soak_node.py                      # 10 minutes (the issue's soak)
    .venv/bin/python benchmarks/soak_node.py --duration 90        # a short check

The node runs in its own process (committed ``tiny`` weights, CPU, best-effort camera QoS as a real camera
offers), this process publishes the frames, a new prompt every ``--prompt-every`` s and a new ROI (a
re-init) every ``--reinit-every`` s, and reads /detections and /diagnostics. Every ``--report-every`` s it
prints the node's RSS, frames processed and dropped (the node's own counters), the end-to-end latency
of that window (image stamp, taken just before publish, to the detections arriving here: both ends on this
machine's wall clock) and the share of its detections on the square (IoU >= 0.5).

The square moves to and fro across the frame (``--motion smooth``, as a camera sees a target). ``--motion
jump`` is the loop of the soaks before 2026-12-20: the square jumps back across the frame (576 px at
1280x720) every 10 frames, which the tracker loses whatever the prompt (and then often follows the background).
For the node's rate while re-detecting, ``--param score_threshold:=0.99`` makes every frame a miss. Passes
(exit 0) when the RSS never grows more than ``--tolerance`` % above its value at ``--baseline-after`` s
(default: the first minute, or half of a shorter run) and no worker error was reported. ``--json`` also writes
the figures.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from mambatrack_ros.ros_env import local_dds_environment

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))  # the DDS helpers the tests use
local_dds_environment()  # as the tests: loopback, a domain of its own, the shared-memory profile

import numpy as np  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from ros_helpers import NodeProcess, RosClient, moving_square, moving_square_box  # noqa: E402
from sensor_msgs.msg import Image, RegionOfInterest  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from vision_msgs.msg import Detection2DArray  # noqa: E402

from mambatrack_ros.evaluation.metrics import iou  # noqa: E402
from msg_adapters import box_to_roi, make_header, make_string, rgb_to_image, stamp_ns  # noqa: E402
from msg_adapters.detections import detections_to_tracks  # noqa: E402
from msg_adapters.diagnostics import read_diagnostics  # noqa: E402

PROMPTS = ("yellow box", "bright square", "the target")
BEST_EFFORT = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


@dataclass
class Window:
    t_s: float
    rss_mib: float
    processed: int
    dropped: int
    published: int
    latency_ms: dict[str, float]
    on_target: float | None  # share of this window's detections with IoU >= 0.5 to the square
    stage_ms: dict[str, float]  # the node's mean per-stage times over its last diagnostics period


@dataclass
class SoakResult:
    duration_s: float
    size: str
    rate_hz: float
    baseline_after_s: float
    motion: str = "smooth"
    windows: list[Window] = field(default_factory=list)
    latency_ms: dict[str, float] = field(default_factory=dict)
    on_target: float | None = None
    processed: int = 0
    dropped: int = 0
    published: int = 0
    worker_errors: int = 0
    rss_baseline_mib: float = 0.0
    rss_max_after_baseline_mib: float = 0.0
    rss_growth_pct: float = 0.0
    passed: bool = False


def percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    a = np.asarray(values)
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


MOTIONS = {"smooth": [*range(0, 40, 4), *range(36, 0, -4)], "jump": list(range(0, 40, 4))}
"""``moving_square`` steps per loop: to and fro (the square moves 16 px a frame at 1280x720), or forth and
back in one frame."""


class Camera(threading.Thread):
    """Publishes pre-built frames at ``rate`` Hz, each stamped with the wall clock just before publish, and
    keeps where the square was at each stamp.

    ``reinit(roi_pub, roi)`` sends the ROI just before the next first frame of the loop, the frame it was
    drawn on: the square is elsewhere on the others, and a ROI there would template the background.
    """

    def __init__(self, publisher, width: int, height: int, rate: float, motion: str = "smooth") -> None:
        super().__init__(name="soak-camera", daemon=True)
        self._pub, self._period = publisher, 1.0 / rate
        steps = MOTIONS[motion]
        self._frames = [rgb_to_image(moving_square(i, height, width)) for i in steps]
        self._boxes = [moving_square_box(i, height, width) for i in steps]
        self.truth: dict[int, tuple[float, float, float, float]] = {}  # stamp (ns) -> the square's box
        self.published = 0
        self.stop_event = threading.Event()
        self._reinit: tuple | None = None

    def reinit(self, roi_pub, roi: tuple[float, float, float, float]) -> None:
        self._reinit = (roi_pub, roi)

    def run(self) -> None:
        next_t = time.monotonic()
        while not self.stop_event.is_set():
            k = self.published % len(self._frames)
            msg = self._frames[k]
            if self._reinit is not None and k == 0:
                roi_pub, roi = self._reinit
                self._reinit = None
                roi_pub.publish(box_to_roi(roi))
            stamp = time.time_ns()
            self.truth[stamp] = self._boxes[k]
            msg.header = make_header(stamp, "camera")
            self._pub.publish(msg)
            self.published += 1
            next_t += self._period
            self.stop_event.wait(max(0.0, next_t - time.monotonic()))


def on_target(camera: Camera, received: list) -> float | None:
    """Share of the received Detection2DArray messages whose box has IoU >= 0.5 with the square at their
    stamp; a message with no detection counts as off. None for no messages.
    """
    if not received:
        return None
    hits = 0
    for msg in received:
        tracks = detections_to_tracks(msg)
        truth = camera.truth.get(stamp_ns(msg.header))
        if tracks and truth is not None:
            hits += float(iou(np.array([tracks[0].box]), np.array([truth]))[0]) >= 0.5
    return hits / len(received)


def soak(duration: float, width: int, height: int, rate: float, prompt_every: float, reinit_every: float,
         report_every: float, baseline_after: float, tolerance_pct: float, log_dir: Path,
         params: tuple[str, ...] = (), motion: str = "smooth") -> SoakResult:
    result = SoakResult(duration, f"{width}x{height}", rate, baseline_after, motion)
    roi = moving_square_box(0, height, width)
    node = NodeProcess(["-m", "mambatrack_ros.node", "--ros-args", "-p", "device:=cpu", "-p", "checkpoint:=tiny",
                        "-p", "diagnostics_period:=1.0", *(a for p in params for a in ("-p", p))],
                      log_dir / "soak_node.log")
    with node, RosClient("soak") as client:
        node.wait_for_log(r"mambatrack ready", timeout=180)
        camera_pub = client.publisher(Image, "image", BEST_EFFORT)
        roi_pub = client.publisher(RegionOfInterest, "init_roi", RELIABLE)
        prompt_pub = client.publisher(String, "prompt", LATCHED)
        detections = client.collect(Detection2DArray, "detections", RELIABLE, maxlen=100_000)
        diagnostics = client.collect(DiagnosticArray, "/diagnostics", RELIABLE, maxlen=100)
        for pub in (camera_pub, roi_pub, prompt_pub):
            client.wait_for_subscribers(pub)
        prompt_pub.publish(make_string(PROMPTS[0]))
        camera = Camera(camera_pub, width, height, rate, motion)
        camera.reinit(roi_pub, roi)  # just before the first frame: a ROI sent earlier may meet a later frame
        start = time.monotonic()
        camera.start()
        next_prompt, next_reinit, next_report = prompt_every, reinit_every, report_every
        prompts, seen = 1, 0
        all_latencies: list[float] = []
        all_received: list = []
        while (elapsed := time.monotonic() - start) < duration:
            time.sleep(0.05)
            if elapsed >= next_prompt:
                prompt_pub.publish(make_string(PROMPTS[prompts % len(PROMPTS)]))
                prompts, next_prompt = prompts + 1, next_prompt + prompt_every
            if elapsed >= next_reinit:
                camera.reinit(roi_pub, roi)
                next_reinit += reinit_every
            if elapsed >= next_report or elapsed + 0.05 >= duration:
                timed = detections.timed
                window = [(t - stamp_ns(m.header)) / 1e6 for t, m in timed[seen:]]
                received = [m for _, m in timed[seen:]]
                seen = len(timed)
                all_latencies += window
                all_received += received
                status = _status(diagnostics)
                w = Window(round(elapsed, 1), node.rss_bytes() / 2**20, int(status.get("frames_processed", 0)),
                           int(status.get("frames_dropped", 0)), camera.published, percentiles(window),
                           on_target(camera, received), _stages(status))
                result.windows.append(w)
                lat = w.latency_ms
                print(f"t={w.t_s:6.1f} s  RSS {w.rss_mib:7.1f} MiB  published {w.published:6d}  "
                      f"processed {w.processed:6d}  dropped {w.dropped:6d}  latency p50/p95/max "
                      + (f"{lat['p50']:.0f}/{lat['p95']:.0f}/{lat['max']:.0f} ms" if lat else "-")
                      + ("" if w.on_target is None else f"  on target {100 * w.on_target:.0f} %")
                      + f"  {status.get('state', '?')} (lost {status.get('frames_lost', 0)})"
                      + ("  stages " + " ".join(f"{k} {v:.1f}" for k, v in w.stage_ms.items()) + " ms"
                         if w.stage_ms else ""), flush=True)
                next_report += report_every
        camera.stop_event.set()
        camera.join(5)
        time.sleep(1.5)
        status = _status(diagnostics)
        assert node.stop() == 0, node.log_text()[-3000:]
    result.latency_ms = percentiles(all_latencies)
    result.on_target = on_target(camera, all_received)
    result.processed, result.dropped = int(status.get("frames_processed", 0)), int(status.get("frames_dropped", 0))
    result.worker_errors, result.published = int(status.get("worker_errors", 0)), camera.published
    base = next((w.rss_mib for w in result.windows if w.t_s >= baseline_after), result.windows[-1].rss_mib)
    after = [w.rss_mib for w in result.windows if w.t_s >= baseline_after] or [base]
    result.rss_baseline_mib, result.rss_max_after_baseline_mib = base, max(after)
    result.rss_growth_pct = 100.0 * (max(after) - base) / base
    result.passed = result.rss_growth_pct <= tolerance_pct and result.worker_errors == 0 and result.processed > 0
    return result


def _stages(status: dict[str, str]) -> dict[str, float]:
    """The node's per-stage mean times (``stage_NAME_ms`` in its diagnostics) by NAME."""
    return {key[len("stage_"):-len("_ms")]: float(value) for key, value in status.items()
            if key.startswith("stage_") and key.endswith("_ms")}


def _status(diagnostics) -> dict[str, str]:
    for msg in reversed(diagnostics.messages):
        for s in read_diagnostics(msg):
            if "mambatrack" in s.name:
                return s.values
    return {}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=600.0, help="seconds (default 600)")
    p.add_argument("--size", default="1280x720", help="frame WIDTHxHEIGHT (default 1280x720)")
    p.add_argument("--rate", type=float, default=30.0, help="camera Hz (default 30)")
    p.add_argument("--prompt-every", type=float, default=30.0, help="seconds between prompt changes")
    p.add_argument("--reinit-every", type=float, default=60.0, help="seconds between re-inits (a new ROI)")
    p.add_argument("--report-every", type=float, default=10.0, help="seconds between RSS / latency lines")
    p.add_argument("--baseline-after", type=float, help="RSS baseline time (default min(60, duration / 2))")
    p.add_argument("--tolerance", type=float, default=5.0, help="allowed RSS growth in %% (default 5)")
    p.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                   help="a node parameter, as ros-args -p takes it (repeatable), e.g. redetect_interval:=4")
    p.add_argument("--motion", choices=sorted(MOTIONS), default="smooth",
                   help="smooth: the square moves to and fro; jump: it jumps back across the frame every 10 frames")
    p.add_argument("--json", type=Path, help="also write the figures here")
    p.add_argument("--log-dir", type=Path, default=Path("/tmp/mambatrack_soak"), help="node log folder")
    args = p.parse_args(argv)
    width, height = (int(v) for v in args.size.lower().split("x"))
    baseline = args.baseline_after if args.baseline_after is not None else min(60.0, args.duration / 2)
    print(f"soak: {args.duration:.0f} s of {width}x{height} at {args.rate:g} Hz, prompt every {args.prompt_every:g} s, "
          f"re-init every {args.reinit_every:g} s, motion {args.motion}, RSS baseline at {baseline:g} s; "
          f"{os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}", flush=True)
    result = soak(args.duration, width, height, args.rate, args.prompt_every, args.reinit_every, args.report_every,
                  baseline, args.tolerance, args.log_dir, tuple(args.param), args.motion)
    lat = result.latency_ms
    print(f"\npublished {result.published}, processed {result.processed}, dropped {result.dropped} "
          f"(newest wins), worker errors {result.worker_errors}")
    if lat:
        print(f"latency p50 {lat['p50']:.0f} ms, p95 {lat['p95']:.0f} ms, max {lat['max']:.0f} ms")
    if result.on_target is not None:
        print(f"on target (IoU >= 0.5 with the square): {100 * result.on_target:.1f} % of the detections")
    print(f"RSS {result.rss_baseline_mib:.1f} MiB at {baseline:g} s, max after {result.rss_max_after_baseline_mib:.1f} "
          f"MiB: {result.rss_growth_pct:+.1f} % (limit {args.tolerance:g} %): {'PASS' if result.passed else 'FAIL'}")
    if args.json:
        args.json.write_text(json.dumps(asdict(result), indent=2) + "\n")
    return 0 if result.passed else 1


if __name__ == "__main__":
    sys.exit(main())
