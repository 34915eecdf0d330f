"""A failing worker step is logged, shown on /diagnostics as an error, and the node keeps serving.

The node runs in this process here (its own rclpy context), so the test can run one real worker step that
fails: ``Tracker.update`` refuses to run while idle. Everything else crosses DDS as in test_node.py.
"""
from __future__ import annotations

import threading
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from ros_helpers import RosClient, moving_square, random_checkpoint
from sensor_msgs.msg import Image, RegionOfInterest
from vision_msgs.msg import Detection2DArray

from mambatrack_ros.node.node import MambaTrackNode
from msg_adapters import box_to_roi, make_header, rgb_to_image, stamp_ns
from msg_adapters.diagnostics import read_diagnostics


def test_worker_exception_is_reported_and_the_node_keeps_serving(tmp_path, capfd):
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = MambaTrackNode(context=context, parameter_overrides=[
        Parameter("checkpoint", value=random_checkpoint(tmp_path)), Parameter("device", value="cpu"),
        Parameter("diagnostics_period", value=0.2), Parameter("image_reliability", value="reliable")])
    node.start()
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    try:
        with RosClient("errors_test") as client:
            diagnostics = client.collect(DiagnosticArray, "/diagnostics", 10)
            detections = client.collect(Detection2DArray, "detections", 10)
            diagnostics.wait_for(timeout=30, what="the first diagnostics")
            node._guarded(node._pipeline.tracker.update, moving_square(0))  # the worker's error path, for real

            def failed(msg):
                return any(s.level == "error" and "RuntimeError" in s.message and s.values["worker_errors"] == "1"
                           for s in read_diagnostics(msg))
            diagnostics.wait_for(failed, 30, what="an error status")
            assert "worker error (node keeps running): RuntimeError" in capfd.readouterr().err

            reliable = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
            camera = client.publisher(Image, "image", reliable)
            roi = client.publisher(RegionOfInterest, "init_roi", reliable)
            client.wait_for_subscribers(camera)
            client.wait_for_subscribers(roi)
            roi.publish(box_to_roi((60.0, 100.0, 40.0, 40.0)))
            deadline = time.monotonic() + 90
            out = None
            while out is None or not out.detections:  # the ROI may reach the worker one frame after the first image
                assert time.monotonic() < deadline, "no detections with a box after the ROI"
                stamp = time.time_ns()
                camera.publish(rgb_to_image(moving_square(1), make_header(stamp, "camera")))
                try:
                    out = detections.wait_for(lambda m: stamp_ns(m.header) == stamp, 5, what="detections")
                except AssertionError:  # a frame waiting when the ROI arrives is dropped: send the next one
                    out = None
            assert len(out.detections) == 1
    finally:
        node.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        spin.join(5)
