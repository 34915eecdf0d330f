"""Measures camera-sized Image transport between two processes, with and without params/fastdds.xml.

WHY: a 640x512 rgb8 frame (983 KB) does not fit Fast DDS's default 512 KiB shared-memory segment; this
shows what the shipped profile changes (latency, frames lost) on the machine it runs on.

    .venv/bin/python benchmarks/dds_image_bench.py            # both configurations, one table
    .venv/bin/python benchmarks/dds_image_bench.py --qos reliable --frames 300 --rate 60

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
WIDTH, HEIGHT = 640, 512


def _qos(kind: str):
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    reliability = ReliabilityPolicy.RELIABLE if kind == "reliable" else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(depth=5, reliability=reliability)


def publish(frames: int, rate: float, qos: str) -> None:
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
    msg = Image(height=HEIGHT, width=WIDTH, encoding="rgb8", step=WIDTH * 3)
    msg.data = bytes(WIDTH * HEIGHT * 3)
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


def subscribe(frames: int, rate: float, qos: str) -> dict:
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
    child = subprocess.Popen([sys.executable, __file__, "--role", "publisher", "--frames", str(frames),
                              "--rate", str(rate), "--qos", qos])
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
        "qos": qos, "rate_hz": rate, "sent": frames, "received": n,
        "lost_pct": round(100.0 * (frames - n) / frames, 1),
        "latency_ms_mean": round(sum(latencies_ms) / n, 2) if n else None,
        "latency_ms_p50": round(latencies_ms[n // 2], 2) if n else None,
        "latency_ms_p95": round(latencies_ms[min(n - 1, int(0.95 * n))], 2) if n else None,
    }


def run_configuration(profile: Path | None, args: argparse.Namespace) -> dict:
    """Runs one subscriber+publisher pair in fresh processes with or without the profile."""
    env = dict(os.environ)
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    if profile is not None:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
    env["ROS_DOMAIN_ID"] = str(random.SystemRandom().randint(1, 101))
    out = subprocess.run([sys.executable, __file__, "--role", "subscriber", "--frames", str(args.frames),
                          "--rate", str(args.rate), "--qos", args.qos],
                         env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--rate", type=float, default=30.0, help="frames per second")
    parser.add_argument("--qos", choices=("best_effort", "reliable"), default="best_effort")
    parser.add_argument("--role", choices=("compare", "subscriber", "publisher"), default="compare",
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 101)))
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if args.role == "publisher":
        publish(args.frames, args.rate, args.qos)
    elif args.role == "subscriber":
        print(json.dumps(subscribe(args.frames, args.rate, args.qos)))
    else:
        print(f"{WIDTH}x{HEIGHT} rgb8 Image ({WIDTH * HEIGHT * 3} B), {args.frames} frames at {args.rate:g} Hz, "
              f"{args.qos}, two processes on loopback")
        for profile in (None, PROFILE):
            r = run_configuration(profile, args)
            name = "params/fastdds.xml" if profile else "Fast DDS defaults"
            print(f"  {name:20s} received {r['received']}/{r['sent']} (lost {r['lost_pct']} %), latency ms "
                  f"mean {r['latency_ms_mean']} p50 {r['latency_ms_p50']} p95 {r['latency_ms_p95']}")


if __name__ == "__main__":
    main()
