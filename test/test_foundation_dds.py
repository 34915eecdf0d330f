"""A Detection2DArray crosses a process boundary intact over DDS (real rclpy, loopback, this run's domain).

Run as a script, this file is the publishing child: conftest has already put the domain, discovery range
and Fast DDS profile into the environment it inherits.
"""
import os
import subprocess
import sys
import time
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

TOPIC = "/foundation/detections"
QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
CHILD_LIFETIME_S = 20.0
PROFILE = Path(__file__).resolve().parents[1] / "params" / "fastdds.xml"


def expected_message():
    """Every field kind of the type set to a distinct non-default value, so a dropped field shows."""
    from geometry_msgs.msg import PoseWithCovariance
    from vision_msgs import msg as vision

    msg = vision.Detection2DArray()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1_700_000_123, 456_789_012
    msg.header.frame_id = "camera_optical"
    for k in range(3):
        det = vision.Detection2D(header=msg.header, id=f"track-{k}")
        centre = vision.Pose2D(position=vision.Point2D(x=100.25 + k, y=50.5 - k), theta=0.125 * k)
        det.bbox = vision.BoundingBox2D(center=centre, size_x=30.0 + k, size_y=20.0 * (k + 1))
        for j in range(k + 1):
            pose = PoseWithCovariance()
            pose.pose.position.x, pose.pose.orientation.w = float(j), 1.0
            pose.covariance[7 * j] = 0.01 * (j + 1)
            det.results.append(vision.ObjectHypothesisWithPose(
                hypothesis=vision.ObjectHypothesis(class_id=f"uav-{j}", score=0.9 - 0.1 * j), pose=pose))
        msg.detections.append(det)
    return msg


def publish_until_killed() -> None:
    from vision_msgs.msg import Detection2DArray

    rclpy.init()
    node = rclpy.create_node("foundation_detections_pub")
    pub = node.create_publisher(Detection2DArray, TOPIC, QOS)
    msg = expected_message()
    end = time.monotonic() + CHILD_LIFETIME_S
    while time.monotonic() < end:  # repeats, so a late match still gets one
        pub.publish(msg)
        time.sleep(0.1)


def test_detection2darray_received_from_another_process():
    from vision_msgs.msg import Detection2DArray

    context = rclpy.Context()
    rclpy.init(context=context)
    child = subprocess.Popen([sys.executable, __file__])
    try:
        node = rclpy.create_node("foundation_detections_sub", context=context)
        received = []
        node.create_subscription(Detection2DArray, TOPIC, received.append, QOS)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 12.0
        while not received and time.monotonic() < deadline and child.poll() is None:
            executor.spin_once(timeout_sec=0.1)
        assert child.poll() is None, f"publisher process exited early with {child.returncode}"
        assert received, "no Detection2DArray arrived from the publisher process within 12 s"
        got, want = received[0], expected_message()
        assert len(got.detections) == 3
        assert list(got.detections[2].results[2].pose.covariance) == list(
            want.detections[2].results[2].pose.covariance)
        assert got == want
    finally:
        child.terminate()
        child.wait(timeout=5)
        rclpy.shutdown(context=context)


def _start_participant(profile: Path) -> str:
    """Output (Fast DDS logs to stdout) of a fresh process that brings up one participant with `profile`."""
    env = dict(os.environ, FASTRTPS_DEFAULT_PROFILES_FILE=str(profile))
    code = "import rclpy; rclpy.init(); rclpy.create_node('foundation_profile_probe').destroy_node(); rclpy.shutdown()"
    done = subprocess.run([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, timeout=30)
    assert done.returncode == 0, done.stdout
    return done.stdout


def test_fastdds_profile_is_loaded_without_errors(tmp_path):
    """Fast DDS only logs a bad profile and carries on with defaults, so check its log; a broken copy shows
    the check can see the difference."""
    assert "XMLPARSER" not in _start_participant(PROFILE)
    broken = tmp_path / "broken.xml"
    broken.write_text(PROFILE.read_text().replace("</segment_size>", "</segment_sizes>"))
    assert "XMLPARSER" in _start_participant(broken)


if __name__ == "__main__":
    publish_until_killed()
