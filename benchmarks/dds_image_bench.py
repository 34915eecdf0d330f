"""Measures camera-sized Image transport between two processes, with and without params/fastdds.xml.

WHY: a 640x512 rgb8 frame (983 KB) does not fit Fast DDS's default 512 KiB shared-memory segment; this
shows what the shipped profile changes (latency, frames lost) on the machine it runs on, and in which of the
two processes it has to be (the camera's, the subscriber's, both).

    .venv/bin/python benchmarks/dds_image_bench.py            # every placement of the profile, one table
    .venv/bin/python benchmarks/dds_image_bench.py --qos reliable --frames 300 --rate 60 --size 1280x720

Each configuration runs in fresh processes (the profile is read once, at DDS start-up), on loopback and a
random ROS domain.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "params" / "fastdds.xml"
TOPIC = "/dds_bench/image"
PLACEMENTS = {"neither": (False, False), "both": (True, True), "publisher only": (False, True),
              "subscriber only": (True, False)}
"""Where the profile is: (in the subscriber's process, in the publisher's)."""


def _qos(kind: str):
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    reliability = ReliabilityPolicy.RELIABLE if kind == "reliable" else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(depth=5, reliability=reliability)


def publish(frames: int, rate: float, qos: str, width: int, height: int) -> None:
    """Child side: waits for the subscriber, then sends `frames` images stamped with wall time in ns."""
    import rclpy
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node("dds_bench_pub")
    pub = node.create_publisher(Image, TOPIC, _qos(qos))
    deadline = time.monotonic() + 10.0
    while pub.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            raise SystemExit("publisher: no subscriber matched within 10 s")
        time.sleep(0.05)
    time.sleep(0.5)  # let the reader's side of the match settle before the first frame
    msg = Image(height=height, width=width, encoding="rgb8", step=width * 3)
    msg.data = bytes(width * height * 3)
    period = 1.0 / rate
    next_t = time.monotonic()
    for i in range(frames):
        now = time.time_ns()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now, 1_000_000_000)
        msg.header.frame_id = str(i)
        pub.publish(msg)
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    time.sleep(0.5)
    node.destroy_node()
    rclpy.shutdown()


def subscribe(frames: int, rate: float, qos: str, size: str, publisher_profile: str) -> dict:
    """Parent side of one configuration: starts the publisher child and collects per-frame latency."""
    import rclpy
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node("dds_bench_sub")
    latencies_ms: list[float] = []

    def on_image(msg: Image) -> None:
        sent = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        latencies_ms.append((time.time_ns() - sent) / 1e6)

    node.create_subscription(Image, TOPIC, on_image, _qos(qos))
    env = dict(os.environ)
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    if publisher_profile:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = publisher_profile
    child = subprocess.Popen([sys.executable, __file__, "--role", "publisher", "--frames", str(frames),
                              "--rate", str(rate), "--qos", qos, "--size", size], env=env)
    while child.poll() is None:
        rclpy.spin_once(node, timeout_sec=0.05)
    for _ in range(20):
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.shutdown()
    if child.returncode != 0:
        raise SystemExit(f"publisher exited with {child.returncode}")
    latencies_ms.sort()
    n = len(latencies_ms)
    return {
        "profile": os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", "(Fast DDS defaults)"),
        "publisher_profile": publisher_profile or "(Fast DDS defaults)",
        "qos": qos, "rate_hz": rate, "sent": frames, "received": n,
        "lost_pct": round(100.0 * (frames - n) / frames, 1),
        "latency_ms_mean": round(sum(latencies_ms) / n, 2) if n else None,
        "latency_ms_p50": round(latencies_ms[n // 2], 2) if n else None,
        "latency_ms_p95": round(latencies_ms[min(n - 1, int(0.95 * n))], 2) if n else None,
    }


def run_configuration(in_subscriber: bool, in_publisher: bool, args: argparse.Namespace) -> dict:
    """Runs one subscriber+publisher pair in fresh processes, the profile in those of the two asked for."""
    env = dict(os.environ)
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    if in_subscriber:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    out = subprocess.run([sys.executable, __file__, "--role", "subscriber", "--frames", str(args.frames),
                          "--rate", str(args.rate), "--qos", args.qos, "--size", args.size,
                          "--publisher-profile", str(PROFILE) if in_publisher else ""],
                         env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--rate", type=float, default=30.0, help="frames per second")
    parser.add_argument("--qos", choices=("best_effort", "reliable"), default="best_effort")
    parser.add_argument("--size", default="640x512", help="WIDTHxHEIGHT of the rgb8 frames (default 640x512)")
    parser.add_argument("--role", choices=("compare", "subscriber", "publisher"), default="compare",
                        help=argparse.SUPPRESS)
    parser.add_argument("--publisher-profile", default="", help=argparse.SUPPRESS)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 101)))
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if args.role == "publisher":
        publish(args.frames, args.rate, args.qos, width, height)
    elif args.role == "subscriber":
        print(json.dumps(subscribe(args.frames, args.rate, args.qos, args.size, args.publisher_profile)))
    else:
        print(f"{width}x{height} rgb8 Image ({width * height * 3} B), {args.frames} frames at {args.rate:g} Hz, "
              f"{args.qos}, two processes on loopback; params/fastdds.xml in the process(es) named")
        for name, (in_subscriber, in_publisher) in PLACEMENTS.items():
            r = run_configuration(in_subscriber, in_publisher, args)
            print(f"  {name:16s} received {r['received']}/{r['sent']} (lost {r['lost_pct']} %), latency ms "
                  f"mean {r['latency_ms_mean']} p50 {r['latency_ms_p50']} p95 {r['latency_ms_p95']}")


if __name__ == "__main__":
    main()
