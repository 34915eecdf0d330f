"""End-to-end node latency against the bare tracker call on the same frames.

    .venv/bin/python benchmarks/bench_node.py [--presets tiny paper] [--frames 40] [--size 640x480] \
        [--threads N] [--hog]

For each preset, per frame: ``Tracker.update`` timed in this process, then the same frame through the node
in its own process over DDS (reliable, one frame in flight, so nothing is dropped), timed from the image
stamp (taken just before publish) to the Detection2DArray arriving back here. Pairing the two per frame
keeps the comparison fair on a shared machine whose load drifts. Target: the median per-frame difference
< max(10 % of the bare median, 3 ms). First, the transport floor: the same frames through the smallest
possible rclpy node (answer on receipt). The node's own per-stage timings come from its /diagnostics.
Weights do not change the speed: without ``mambatrack_ros/weights/<preset>.pt`` a random-weight
checkpoint of the preset is used. Frames: a real UAV123 sequence from ../shared/data when present, else a
synthetic scene.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from mambatrack_ros.ros_env import local_dds_environment

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))  # the DDS helpers the tests use
local_dds_environment()  # as the tests: loopback, a domain of its own, the shared-memory profile
from hog import cpu_hog  # noqa: E402

from mambatrack_ros.runtime_threads import add_threads_argument, apply_threads, prepare_environment  # noqa: E402

prepare_environment()  # as the node does: this process's idle OpenMP threads must not spin beside it
import cv2  # noqa: E402
import numpy as np  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from ros_helpers import NodeProcess, RosClient, moving_square, moving_square_box, random_checkpoint  # noqa: E402
from sensor_msgs.msg import Image, RegionOfInterest  # noqa: E402
from vision_msgs.msg import Detection2DArray  # noqa: E402

from mambatrack_ros.tracking.tracker import Tracker, TrackerConfig  # noqa: E402
from msg_adapters import box_to_roi, make_header, rgb_to_image, stamp_ns  # noqa: E402
from msg_adapters.diagnostics import read_diagnostics  # noqa: E402

SEQUENCE = REPO.parent / "shared" / "data" / "tracking" / "uav123_10fps_boat1"


def load_frames(count: int) -> tuple[list[np.ndarray], tuple[float, float, float, float], str]:
    if SEQUENCE.is_dir():
        paths = sorted((SEQUENCE / "img").iterdir())[:count]
        gt = (SEQUENCE / "groundtruth_rect.txt").read_text().split()[0].replace(",", " ").split()
        frames = [np.ascontiguousarray(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)) for p in paths]
        return frames, tuple(float(v) for v in gt), f"{SEQUENCE.name} {frames[0].shape[1]}x{frames[0].shape[0]}"
    frames = [moving_square(i % 40, 720, 1280) for i in range(count)]
    return frames, moving_square_box(0, 720, 1280), "synthetic 1280x720"


def checkpoint_for(preset: str, tmp: Path) -> str:
    trained = REPO / "mambatrack_ros" / "weights" / f"{preset}.pt"
    return str(trained) if trained.is_file() else random_checkpoint(tmp, preset)


def paired(config: TrackerConfig, checkpoint: str, frames: list[np.ndarray], box, warmup: int,
           log: Path, threads: int) -> tuple[list[float], list[float], dict[str, float]]:
    """Per frame: the bare ``Tracker.update`` here, then the same frame through the node, so both see the
    same machine load (a shared 2-core machine drifts by 2x within a minute).

    The loop runs on a side thread, as the node's worker does: on an oversubscribed machine, torch called
    from the main thread ran ~10x slower than from a side thread of the same process (OpenMP pool
    contention), which would distort the comparison.
    """
    reliable = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    tracker = Tracker(config)
    bare_ms: list[float] = []
    node_ms: list[float] = []
    with RosClient("bench_node") as client:
        camera = client.publisher(Image, "image", reliable)
        roi = client.publisher(RegionOfInterest, "init_roi", reliable)
        detections = client.collect(Detection2DArray, "detections", 10, maxlen=100)
        diagnostics = client.collect(DiagnosticArray, "/diagnostics", 10, maxlen=1000)
        args = ["-m", "mambatrack_ros.node", "--ros-args", "-p", f"checkpoint:={checkpoint}", "-p",
                f"device:={config.device}", "-p", "image_reliability:=reliable", "-p", "score_threshold:=0.0",
                "-p", f"threads:={threads}"]
        with NodeProcess(args, log) as node:
            node.wait_for_log("mambatrack ready", timeout=300)
            client.wait_for_subscribers(camera)
            client.wait_for_subscribers(roi)
            roi.publish(box_to_roi(box))
            time.sleep(1.0)
            messages = [rgb_to_image(f, make_header(0, "camera")) for f in frames]

            def loop() -> None:
                tracker.initialize(frames[0], box)
                for i, msg in enumerate(messages):
                    if i:
                        start = time.perf_counter()
                        tracker.update(frames[i])
                        bare = (time.perf_counter() - start) * 1e3
                    msg.header = make_header(time.time_ns(), "camera")
                    stamp = stamp_ns(msg.header)
                    camera.publish(msg)
                    out = detections.wait_for(lambda m: stamp_ns(m.header) == stamp, 120, what=f"frame {i}")
                    received = next(t for t, m in detections.timed if m is out)
                    if i > warmup:  # frame 0 starts both tracks; the next `warmup` warm the caches
                        if not out.detections:
                            raise RuntimeError(f"frame {i}: the node was not tracking; see {log}")
                        bare_ms.append(bare)
                        node_ms.append((received - stamp) / 1e6)

            worker = threading.Thread(target=loop)
            worker.start()
            worker.join()
            time.sleep(1.5)  # one more diagnostics window
    if len(node_ms) != len(frames) - 1 - warmup:
        raise RuntimeError(f"the paired loop stopped early; see {log}")
    return bare_ms, node_ms, stage_means(diagnostics.messages)


ECHO = """
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from vision_msgs.msg import Detection2DArray
from msg_adapters.cdr import image_from_cdr
from msg_adapters.detections import make_detections
rclpy.init()
node = rclpy.create_node("echo")
pub = node.create_publisher(Detection2DArray, "detections", 10)
node.create_subscription(Image, "image", lambda raw: pub.publish(make_detections(image_from_cdr(raw).header, None)),
                         QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE), raw=True)
node.get_logger().info("echo ready")
try:
    rclpy.spin(node)
except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
    pass
"""


def transport_floor(frames: list[np.ndarray], log: Path) -> list[float]:
    """The same round trip through the smallest possible rclpy node (answer on receipt, no tracking)."""
    reliable = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    with RosClient("bench_echo") as client:
        camera = client.publisher(Image, "image", reliable)
        detections = client.collect(Detection2DArray, "detections", 10, maxlen=100)
        with NodeProcess(["-c", ECHO], log) as echo:
            echo.wait_for_log("echo ready", timeout=120)
            client.wait_for_subscribers(camera)
            client.wait_for_publishers("detections")
            times = []
            for msg in (rgb_to_image(f, make_header(0, "camera")) for f in frames):
                msg.header = make_header(time.time_ns(), "camera")
                stamp = stamp_ns(msg.header)
                camera.publish(msg)
                out = detections.wait_for(lambda m: stamp_ns(m.header) == stamp, 60, what="echo")
                times.append((next(t for t, m in detections.timed if m is out) - stamp) / 1e6)
    return times[3:]


def stage_means(messages: list[DiagnosticArray]) -> dict[str, float]:
    """The node's own per-stage worker timings, averaged over its diagnostics windows."""
    sums: dict[str, list[float]] = {}
    for msg in messages:
        for status in read_diagnostics(msg):
            for key, value in status.values.items():
                if key.startswith("stage_") and value:
                    sums.setdefault(key[len("stage_"):-len("_ms")], []).append(float(value))
    return {name: statistics.mean(values) for name, values in sums.items()}


def summary(times: list[float]) -> str:
    q = statistics.quantiles(times, n=10)
    return f"median {statistics.median(times):8.2f}  mean {statistics.mean(times):8.2f}  p90 {q[-1]:8.2f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--size", default="", help="resize frames to WxH (e.g. 640x480) to see transport cost")
    parser.add_argument("--hog", action="store_true", help="run it all beside a CPU hog (one busy core)")
    add_threads_argument(parser)  # here and in the node
    args = parser.parse_args()
    threads = apply_threads(args.threads)
    frames, box, source = load_frames(args.frames + 1)
    if args.size:
        width, height = (int(v) for v in args.size.lower().split("x"))
        sx, sy = width / frames[0].shape[1], height / frames[0].shape[0]
        frames = [cv2.resize(f, (width, height), interpolation=cv2.INTER_AREA) for f in frames]
        box = (box[0] * sx, box[1] * sy, box[2] * sx, box[3] * sy)
        source += f" resized to {width}x{height}"
    print(f"frames: {source}, {len(frames) - 1 - args.warmup} timed after {args.warmup} warm-up; "
          f"device {args.device}; {os.cpu_count()} CPUs, {threads} torch thread(s); load {os.getloadavg()[0]:.1f}"
          f"{'; beside a CPU hog' if args.hog else ''}")
    failed = False
    with tempfile.TemporaryDirectory() as tmp, cpu_hog(args.hog):
        floor = transport_floor(frames, Path(tmp) / "echo.log")
        print(f"\n[transport] image out, empty Detection2DArray back, no work   {summary(floor)}")
        for preset in args.presets:
            checkpoint = checkpoint_for(preset, Path(tmp))
            config = TrackerConfig(checkpoint=checkpoint, device=args.device, score_threshold=0.0)
            bare, node, stages = paired(config, checkpoint, frames, box, args.warmup, Path(tmp) / f"{preset}.log",
                                        threads)
            base = statistics.median(bare)
            added = statistics.median([n - b for n, b in zip(node, bare)])
            allowed = max(0.1 * base, 3.0)
            failed |= added >= allowed
            print(f"\n[{preset}] latency in ms ({'random' if 'random' in checkpoint else 'trained'} weights)")
            print(f"  bare Tracker.update          {summary(bare)}")
            print(f"  node, stamp -> detections    {summary(node)}")
            print("  node worker stages (mean)   " + "  ".join(f"{k} {v:.2f}" for k, v in stages.items()))
            print(f"  node adds {added:+.2f} ms (median of per-frame differences) on a {base:.2f} ms bare median; "
                  f"target < {allowed:.2f} ms: {'PASS' if added < allowed else 'FAIL'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
