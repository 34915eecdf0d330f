"""The live node in its own process, driven over real DDS from this process (random-weight tiny model).

One node process serves the whole module (start-up loads torch and the model); tests run in file order and
the last one stops it with SIGINT.
"""
from __future__ import annotations

import re
import statistics
import time

import cv2
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from ros_helpers import REPO, NodeProcess, RosClient, moving_square, random_checkpoint, wait_until
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CompressedImage, Image, RegionOfInterest
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger
from vision_msgs.msg import Detection2DArray

from mambatrack_ros.runtime_threads import DEFAULT_THREADS
from msg_adapters import (
    array_to_image,
    box_to_roi,
    image_to_rgb,
    make_header,
    make_string,
    parse_scale_16bit,
    rgb_to_compressed,
    rgb_to_image,
    stamp_ns,
)
from msg_adapters.detections import detections_to_tracks
from msg_adapters.diagnostics import read_diagnostics

H, W = 240, 320
PROMPT = "yellow box"
ROI = (60.0, 100.0, 40.0, 40.0)
BEST_EFFORT = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)
RELIABLE = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Harness:
    """The test side of the conversation with one node process."""

    def __init__(self, client: RosClient, proc: NodeProcess, prompt_pub) -> None:
        self.client, self.proc, self.prompt_pub = client, proc, prompt_pub
        self.camera = client.publisher(Image, "image", BEST_EFFORT)
        self.roi_pub = client.publisher(RegionOfInterest, "init_roi", RELIABLE)
        self.detections = client.collect(Detection2DArray, "detections", RELIABLE, maxlen=5000)
        self.diagnostics = client.collect(DiagnosticArray, "/diagnostics", RELIABLE, maxlen=50)
        self.sent: set[int] = set()
        self._frame = 0

    def image(self, stamp: int | None = None, frame=None) -> Image:
        self._frame += 1
        stamp = time.time_ns() if stamp is None else stamp
        self.sent.add(stamp)
        return rgb_to_image(moving_square(self._frame % 40) if frame is None else frame, make_header(stamp, "camera"))

    def result(self, msg: Image | CompressedImage, publisher=None, timeout: float = 90.0) -> Detection2DArray:
        """Publish ``msg`` (again every 3 s: best effort may lose it) until its detections come back."""
        publisher = publisher or self.camera
        stamp = stamp_ns(msg.header)
        deadline = time.monotonic() + timeout
        while True:
            publisher.publish(msg)
            try:
                return self.detections.wait_for(lambda d: stamp_ns(d.header) == stamp, 3.0,
                                                what=f"detections stamped {stamp}")
            except AssertionError:
                if time.monotonic() > deadline:
                    raise AssertionError(f"no detections for stamp {stamp} in {timeout} s\n"
                                         f"{self.proc.log_text()[-3000:]}") from None

    def tracking(self, timeout: float = 90.0, frame=None) -> Detection2DArray:
        """Send frames until one comes back with a detection (the ROI may land one frame late)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            out = self.result(self.image(frame=frame))
            if out.detections:
                return out
        raise AssertionError("no non-empty detections")

    def start(self, box=ROI, frame=None) -> Detection2DArray:
        self.roi_pub.publish(box_to_roi(box))
        return self.tracking(frame=frame)

    def set_parameter(self, name: str, value) -> tuple[bool, str]:
        kinds = {bool: (ParameterType.PARAMETER_BOOL, "bool_value"),
                 str: (ParameterType.PARAMETER_STRING, "string_value"),
                 float: (ParameterType.PARAMETER_DOUBLE, "double_value"),
                 int: (ParameterType.PARAMETER_INTEGER, "integer_value")}
        kind, field = kinds[type(value)]
        request = SetParameters.Request(parameters=[ParameterMsg(
            name=name, value=ParameterValue(type=kind, **{field: value}))])
        (result,) = self.client.call(SetParameters, "/mambatrack/set_parameters", request, timeout=60).results
        return result.successful, result.reason

    def fresh_status(self):
        """The node's next diagnostics status (published after this call)."""
        self.diagnostics.clear()
        return self.status(lambda s: True)

    def status(self, predicate, timeout: float = 30.0):
        """The first diagnostics status of our node satisfying ``predicate``."""
        def match(msg):
            return any("mambatrack" in s.name and predicate(s) for s in read_diagnostics(msg))
        msg = self.diagnostics.wait_for(match, timeout, what="matching diagnostics")
        return next(s for s in read_diagnostics(msg) if "mambatrack" in s.name)


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("node")
    checkpoint = random_checkpoint(tmp)
    with RosClient("mambatrack_test") as client:
        prompt_pub = client.publisher(String, "prompt", LATCHED)
        prompt_pub.publish(make_string(PROMPT))  # before the node exists: must still reach it
        proc = NodeProcess(["-m", "mambatrack_ros.node", "--ros-args", "--params-file",
                            str(REPO / "params" / "mambatrack.yaml"), "-p", f"checkpoint:={checkpoint}",
                            "-p", "device:=cpu", "-p", "score_threshold:=0.0", "-p", "diagnostics_period:=0.5"],
                           tmp / "node.log")
        try:
            proc.wait_for_log(r"mambatrack ready", timeout=180)
            h = Harness(client, proc, prompt_pub)
            client.wait_for_subscribers(h.camera)
            client.wait_for_subscribers(h.roi_pub)
            client.wait_for_publishers("detections")
            yield h
        finally:
            proc.stop()


def test_prompt_published_before_the_node_started_is_received(harness):
    harness.proc.wait_for_log(rf"prompt set: '{PROMPT}'", timeout=60)


def test_threads_default_is_one(harness):
    harness.proc.wait_for_log(rf"mambatrack ready: .* {DEFAULT_THREADS} thread\(s\)", timeout=5)


def test_best_effort_camera_gets_detections_with_the_image_header(harness):
    out = harness.start()
    assert out.header.frame_id == "camera" and stamp_ns(out.header) in harness.sent
    (track,) = detections_to_tracks(out)
    assert track.class_id == PROMPT and track.track_id == "1" and 0.0 <= track.score <= 1.0
    x, y, w, h = track.box
    assert 0 <= x and 0 <= y and x + w <= W + 1e-6 and y + h <= H + 1e-6 and w > 0 and h > 0
    for msg in harness.detections.messages:  # every output belongs to an image we sent, header copied
        assert stamp_ns(msg.header) in harness.sent and msg.header.frame_id == "camera"
        assert all(stamp_ns(d.header) == stamp_ns(msg.header) for d in msg.detections)


def test_reliable_camera_also_matches(harness):
    reliable_camera = harness.client.publisher(Image, "image",
                                               QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
    harness.client.wait_for_subscribers(reliable_camera)
    assert harness.result(harness.image(), publisher=reliable_camera).detections
    harness.client.node.destroy_publisher(reliable_camera)


def test_compressed_images_after_subscribing_at_run_time(harness):
    ok, reason = harness.set_parameter("subscribe_compressed", True)
    assert ok, reason
    compressed = harness.client.publisher(CompressedImage, "image/compressed", BEST_EFFORT)
    harness.client.wait_for_subscribers(compressed)
    stamp = time.time_ns()
    harness.sent.add(stamp)
    msg = rgb_to_compressed(moving_square(3), make_header(stamp, "camera"), "jpeg")
    assert harness.result(msg, publisher=compressed).detections
    harness.client.node.destroy_publisher(compressed)
    assert harness.set_parameter("subscribe_compressed", False)[0]


def test_debug_and_enhanced_images_carry_the_image_header(harness):
    debug = harness.client.collect(Image, "debug_image", RELIABLE, maxlen=20)
    enhanced = harness.client.collect(Image, "enhanced_image", RELIABLE, maxlen=20)
    try:
        def both(stamp):
            return any(stamp_ns(m.header) == stamp for m in debug.messages) and \
                any(stamp_ns(m.header) == stamp for m in enhanced.messages)
        deadline = time.monotonic() + 90
        while True:  # the node computes them only once it has seen our subscriptions
            msg = harness.image()
            harness.result(msg)
            stamp = stamp_ns(msg.header)
            try:
                wait_until(lambda: both(stamp), 3.0, what="debug and enhanced images")
                break
            except AssertionError:
                assert time.monotonic() < deadline, "no debug/enhanced images"
        d = next(m for m in debug.messages if stamp_ns(m.header) == stamp)
        e = next(m for m in enhanced.messages if stamp_ns(m.header) == stamp)
        assert (d.height, d.width, d.header.frame_id) == (H, W, "camera")
        assert (e.height, e.width, e.header.frame_id) == (256, 256, "camera")
    finally:
        harness.client.stop_collecting(debug)
        harness.client.stop_collecting(enhanced)


def test_16bit_images_become_8bit_by_the_scale_16bit_parameter(harness):
    """A thermal camera's mono16 counts (a band of 2040 of 65536), seen through the debug image's frame."""
    debug = harness.client.collect(Image, "debug_image", RELIABLE, maxlen=20)
    counts = 7000 + cv2.cvtColor(moving_square(5), cv2.COLOR_RGB2GRAY).astype(np.uint16) * 8

    def seen(scale: str) -> np.ndarray:
        deadline = time.monotonic() + 90
        while True:  # the node draws debug images only once it has seen our subscription
            stamp = time.time_ns()
            harness.sent.add(stamp)
            harness.result(array_to_image(counts, "mono16", make_header(stamp, "camera")))
            try:
                wait_until(lambda: any(stamp_ns(m.header) == stamp for m in debug.messages), 3.0, what=scale)
                return image_to_rgb(next(m for m in debug.messages if stamp_ns(m.header) == stamp))
            except AssertionError:
                assert time.monotonic() < deadline, f"no debug image with scale_16bit {scale}"

    def share_equal(picture: np.ndarray, scale: str) -> float:  # the overlay covers the rest
        return float((picture == image_to_rgb(array_to_image(counts, "mono16"), parse_scale_16bit(scale))).mean())

    try:
        for scale in ("auto", "full", "7000,8000"):
            ok, reason = harness.set_parameter("scale_16bit", scale)
            assert ok, reason
            picture = seen(scale)
            others = [share_equal(picture, other) for other in ("auto", "full", "7000,8000") if other != scale]
            assert share_equal(picture, scale) > 0.8 and max(others) < 0.2, (scale, others)
        ok, reason = harness.set_parameter("scale_16bit", "9000,7000")
        assert not ok and "scale_16bit" in reason and "LO < HI" in reason, reason
    finally:
        harness.client.stop_collecting(debug)
        assert harness.set_parameter("scale_16bit", "auto")[0]


def test_disable_stops_output_and_enable_resumes(harness):
    response = harness.client.call(SetBool, "enable", SetBool.Request(data=False))
    assert response.success, response.message
    stamps = []
    for _ in range(5):
        msg = harness.image()
        stamps.append(stamp_ns(msg.header))
        harness.camera.publish(msg)
        time.sleep(0.3)
    time.sleep(2.0)
    assert not [m for m in harness.detections.messages if stamp_ns(m.header) in stamps]
    assert harness.client.call(SetBool, "enable", SetBool.Request(data=True)).success
    assert harness.result(harness.image()).detections


def test_a_burst_of_service_calls_is_answered_in_full(harness):
    """A fleet manager calling every node at once: at the default service queue of 10 the rest went unanswered."""
    client = harness.client.node.create_client(SetBool, "enable", qos_profile=QoSProfile(depth=1000))
    try:
        assert client.wait_for_service(timeout_sec=15)
        futures = [client.call_async(SetBool.Request(data=True)) for _ in range(100)]
        wait_until(lambda: all(f.done() for f in futures), 60,
                   what=f"answers to 100 calls ({sum(f.done() for f in futures)} so far)")
        assert all(f.result().success for f in futures)
    finally:
        harness.client.node.destroy_client(client)
    assert harness.tracking().detections


def test_reset_goes_idle_until_the_next_roi(harness):
    before = detections_to_tracks(harness.tracking())[0].track_id
    response = harness.client.call(Trigger, "reset", Trigger.Request())
    assert response.success
    wait_until(lambda: not harness.result(harness.image()).detections, 60, interval=0, what="idle after reset")
    after = detections_to_tracks(harness.start())[0].track_id
    assert after != before


def _bad_image(**fields) -> Image:
    base = dict(height=H, width=W, encoding="rgb8", step=W * 3, data=bytes(H * W * 3))
    base.update(fields)
    return Image(header=make_header(time.time_ns(), "camera"), **base)


BAD_IMAGES = {
    "unsupported encoding": (dict(encoding="32FC1", step=W * 4, data=bytes(H * W * 4)),
                             r"image ignored: sensor_msgs/Image.encoding = '32FC1'"),
    "data shorter than height*step": (dict(data=bytes(H * W * 3 - 10)),
                                      r"image ignored: sensor_msgs/Image.data = .*shorter than height \* step"),
    "zero-size image": (dict(height=0, data=b""), r"image ignored: sensor_msgs/Image.height = 0"),
}


@pytest.mark.parametrize("case", list(BAD_IMAGES))
def test_bad_image_warns_and_tracking_continues(harness, case):
    fields, pattern = BAD_IMAGES[case]
    track_id = detections_to_tracks(harness.tracking())[0].track_id
    mark = harness.proc.mark()
    bad = _bad_image(**fields)
    deadline = time.monotonic() + 60
    while True:  # best effort: resend until the node has seen it
        harness.camera.publish(bad)
        try:
            harness.proc.wait_for_log(pattern, timeout=3, start=mark)
            break
        except AssertionError:
            assert time.monotonic() < deadline, harness.proc.log_text(mark)
    (track,) = detections_to_tracks(harness.result(harness.image()))
    assert track.track_id == track_id and track.class_id == PROMPT


@pytest.mark.parametrize("case,pattern", [
    ("roi outside the image", r"ROI \(5000.0, 10.0, 20.0, 20.0\) lies outside the 320x240 image"),
    ("empty prompt", r"prompt topic: prompt is empty"),
    ("100 kB prompt", r"prompt topic: prompt has 100000 characters, more than max_prompt_length=1000"),
])
def test_bad_command_warns_and_tracking_continues(harness, case, pattern):
    track_id = detections_to_tracks(harness.tracking())[0].track_id
    mark = harness.proc.mark()
    if case == "roi outside the image":
        harness.roi_pub.publish(box_to_roi((5000.0, 10.0, 20.0, 20.0)))
    else:
        harness.prompt_pub.publish(make_string("   " if case == "empty prompt" else "x" * 100_000))
    out = harness.tracking()  # the ROI is checked against the next frame
    harness.proc.wait_for_log(pattern, timeout=30, start=mark)
    (track,) = detections_to_tracks(out if case != "roi outside the image" else harness.tracking())
    assert track.track_id == track_id and track.class_id == PROMPT


def test_a_publisher_cycling_prompts_gets_a_log_line_per_prompt_not_per_change(harness):
    harness.start()
    mark = harness.proc.mark()
    for i in range(20):  # 20 changes, each taken by the idle worker on its own
        harness.prompt_pub.publish(make_string("red car" if i % 2 == 0 else "blue truck"))
        time.sleep(0.05)
    harness.diagnostics.clear()
    harness.status(lambda s: s.values.get("prompt") == "blue truck")  # the last one is in force
    assert len(re.findall(r"prompt set: '(red car|blue truck)'", harness.proc.log_text(mark))) == 2
    harness.prompt_pub.publish(make_string(PROMPT))
    harness.status(lambda s: s.values.get("prompt") == PROMPT)
    (track,) = detections_to_tracks(harness.tracking())
    assert track.class_id == PROMPT


def test_a_valid_prompt_then_a_bad_one_while_the_node_is_busy_keeps_the_valid_one(harness, tmp_path):
    """Each message is read and checked: with a subscription depth of 1 the bad one displaced the good one unread."""
    harness.start()
    other = random_checkpoint(tmp_path, seed=1)  # other weights: reloading them keeps the executor busy a while
    client = harness.client.node.create_client(SetParameters, "/mambatrack/set_parameters")
    try:
        assert client.wait_for_service(timeout_sec=15)
        request = SetParameters.Request(parameters=[ParameterMsg(name="checkpoint", value=ParameterValue(
            type=ParameterType.PARAMETER_STRING, string_value=other))])
        future = client.call_async(request)
        time.sleep(0.1)  # the reload has begun
        harness.prompt_pub.publish(make_string("silver drone"))
        harness.prompt_pub.publish(make_string("   "))
        wait_until(future.done, 60, what="the reload")
        assert future.result().results[0].successful
    finally:
        harness.client.node.destroy_client(client)
    harness.diagnostics.clear()
    harness.status(lambda s: s.values.get("prompt") == "silver drone")
    harness.prompt_pub.publish(make_string(PROMPT))
    harness.status(lambda s: s.values.get("prompt") == PROMPT)


def test_parameters_are_validated_and_applied_at_run_time(harness):
    ok, reason = harness.set_parameter("score_threshold", 2.0)
    assert not ok and "score_threshold" in reason
    ok, reason = harness.set_parameter("image_reliability", "sometimes")
    assert not ok and "image_reliability" in reason
    ok, reason = harness.set_parameter("checkpoint", "/nonexistent/model.pt")
    assert not ok and "/nonexistent/model.pt" in reason
    ok, reason = harness.set_parameter("lost_frames", 0)
    assert not ok and "lost_frames" in reason
    ok, reason = harness.set_parameter("threads", 1)
    assert not ok and "threads is only read at start" in reason
    mark = harness.proc.mark()
    ok, reason = harness.set_parameter("enhance_mode", "never")
    assert ok, reason
    harness.proc.wait_for_log(r"parameters applied: enhance_mode", timeout=10, start=mark)
    assert harness.tracking().detections
    assert harness.status(lambda s: s.values.get("enhancer") == "off").values["device"] == "cpu"


def test_corrupt_checkpoint_at_run_time_is_rejected_and_the_old_model_keeps_tracking(harness, tmp_path):
    track_id = detections_to_tracks(harness.tracking())[0].track_id
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 20)  # a zip header, then garbage
    ok, reason = harness.set_parameter("checkpoint", str(corrupt))
    assert not ok and str(corrupt) in reason and "not a PyTorch checkpoint" in reason, reason
    for _ in range(3):
        (track,) = detections_to_tracks(harness.tracking())
        assert track.track_id == track_id, "the same track goes on, on the old model"


def test_diagnostics_report_state_rate_latency_drops_device(harness):
    harness.tracking()
    status = harness.status(lambda s: s.values.get("state") == "tracking" and s.values.get("latency_ms_mean"))
    assert status.level == "ok" and status.hardware_id == "cpu"
    for key in ("rate_hz", "frames_dropped", "frames_processed", "enhancer", "device", "track_id", "prompt"):
        assert key in status.values
    width, height = (float(v) for v in status.values["size_scale"].split(" x "))  # size_calibration's factors
    assert 1 / 1.5 <= width <= 1.5 and 1 / 1.5 <= height <= 1.5
    assert int(status.values["frames_processed"]) > 0 and float(status.values["latency_ms_mean"]) > 0


def test_diagnostics_report_redetecting_with_frames_lost_and_coverage(harness):
    harness.tracking()
    changes = [("redetect_threshold", 1.0), ("score_threshold", 1.0), ("lost_frames", 1), ("redetect_windows", 2)]
    try:
        for name, value in changes:  # a score is < 1: every frame a miss, and nothing re-detected
            assert harness.set_parameter(name, value)[0], name
        for _ in range(4):
            assert not harness.result(harness.image()).detections, "no detection while lost"
        status = harness.status(lambda s: s.values.get("state") == "redetecting"
                                and float(s.values.get("redetect_coverage", 0)) > 0)
        assert status.level == "warn" and "re-detecting" in status.message and "of the frame searched" in status.message
        assert int(status.values["frames_lost"]) >= 1 and float(status.values["redetect_coverage"]) <= 1
    finally:
        for name, value in [("redetect_windows", 2), ("lost_frames", 5), ("score_threshold", 0.0),
                            ("redetect_threshold", 0.5)]:  # back to the parameter file's values
            assert harness.set_parameter(name, value)[0], name
    assert harness.tracking().detections
    assert harness.status(lambda s: s.values.get("state") == "tracking").values["frames_lost"] == "0"


def test_use_sim_time_stamps_and_latency_follow_the_ros_clock(harness):
    clock = harness.client.publisher(Clock, "/clock", RELIABLE)
    sim_ns = 1_000 * 10**9
    ok, reason = harness.set_parameter("use_sim_time", True)
    assert ok, reason
    try:
        harness.client.wait_for_subscribers(clock)
        deadline = time.monotonic() + 90
        while True:  # latency = sim now - stamp = exactly 100 ms of ROS time, however long the work takes
            clock.publish(Clock(clock=make_header(sim_ns).stamp))
            harness.result(harness.image(stamp=sim_ns - 100_000_000))
            try:
                harness.status(lambda s: s.values.get("latency_ms_max") == "100"
                                        and s.values.get("latency_ms_mean") == "100", timeout=2)  # all 100
                break
            except AssertionError:
                assert time.monotonic() < deadline, "no diagnostics with sim-time latency"
        assert stamp_ns(harness.diagnostics.messages[-1].header) == sim_ns  # stamped with ROS time, not wall
    finally:
        assert harness.set_parameter("use_sim_time", False)[0]
        harness.client.node.destroy_publisher(clock)


def test_clock_going_back_resets_the_track_and_the_latencies(harness):
    """A bag played with --loop under use_sim_time: /clock jumps back to the bag's start."""
    clock = harness.client.publisher(Clock, "/clock", RELIABLE)
    later, earlier = 3_000 * 10**9, 2_000 * 10**9
    assert harness.set_parameter("use_sim_time", True)[0]
    try:
        harness.client.wait_for_subscribers(clock)
        clock.publish(Clock(clock=make_header(later).stamp))
        harness.roi_pub.publish(box_to_roi(ROI))
        k = 0
        deadline = time.monotonic() + 90
        while not harness.result(harness.image(stamp=later - 50_000_000 + k)).detections:
            assert time.monotonic() < deadline, "not tracking on sim time"
            k += 1
        mark = harness.proc.mark()
        clock.publish(Clock(clock=make_header(earlier).stamp))
        harness.proc.wait_for_log(r"ROS time jumped back 1000.000 s .*track reset", timeout=30, start=mark)
        assert not harness.result(harness.image(stamp=earlier - 50_000_000)).detections, "idle after the jump"
        k = 1
        while True:  # the next windows hold only latencies of the new timeline: 50 ms, none negative
            harness.result(harness.image(stamp=earlier - 50_000_000 + k))
            try:
                harness.status(lambda s: s.values.get("latency_ms_max") == "50", timeout=2)
                break
            except AssertionError:
                assert time.monotonic() < deadline, "latency statistics not restarted"
                k += 1
    finally:
        assert harness.set_parameter("use_sim_time", False)[0]
        harness.client.node.destroy_publisher(clock)


def test_flood_of_1080p_frames_keeps_memory_and_latency_bounded(harness):
    """60 Hz of 1920x1080 rgb8 for 10 s: the node must drop, not queue."""
    big_h, big_w = 1080, 1920
    frame = moving_square(0, big_h, big_w)
    harness.start((360.0, 450.0, 240.0, 180.0), frame)
    msg = harness.image(frame=frame)
    rss0 = harness.proc.rss_bytes()
    before = harness.fresh_status().values
    dropped0, received0 = int(before["frames_dropped"]), int(before["frames_received"])
    flood: set[int] = set()
    rss_max, start = rss0, time.monotonic()
    next_rss = start
    for k in range(600):
        tick = start + k / 60.0
        time.sleep(max(0.0, tick - time.monotonic()))
        msg.header = make_header(time.time_ns(), "camera")
        flood.add(stamp_ns(msg.header))
        harness.camera.publish(msg)
        if time.monotonic() >= next_rss:
            rss_max, next_rss = max(rss_max, harness.proc.rss_bytes()), next_rss + 0.5
    elapsed = time.monotonic() - start
    time.sleep(3.0)
    rss_max = max(rss_max, harness.proc.rss_bytes())
    got = sorted((stamp_ns(m.header), t) for t, m in harness.detections.timed if stamp_ns(m.header) in flood)
    latencies = [(t - s) / 1e9 for s, t in got]
    gaps = [(b - a) / 1e9 for (a, _), (b, _) in zip(got, got[1:])]
    after = harness.fresh_status().values
    dropped, received = int(after["frames_dropped"]) - dropped0, int(after["frames_received"]) - received0
    print(f"\nflood: published {len(flood)} in {elapsed:.1f} s, node received {received}, dropped in the mailbox "
          f"{dropped}, results {len(got)}, "
          f"latency median {statistics.median(latencies):.3f} s max {max(latencies):.3f} s, "
          f"RSS {rss0 / 2**20:.0f} -> max {rss_max / 2**20:.0f} MiB")
    assert len(got) >= 3, "the node stopped producing results under load"
    assert dropped > 0 and len(got) < len(flood)
    assert rss_max - rss0 < 300 * 2**20, "memory grew with the flood"
    period = max(gaps)  # the slowest processing step seen
    assert max(latencies) < max(3.0, 3.0 * period), "latency is larger than a few processing steps"
    third = max(1, len(latencies) // 3)
    assert statistics.mean(latencies[-third:]) < statistics.mean(latencies[:third]) + period + 0.5, "latency grew"


def test_bad_start_parameters_exit_with_the_reason(tmp_path):
    for bad, name in (("score_threshold:=5.0", "score_threshold"), ("threads:=-2", "threads")):
        proc = NodeProcess(["-m", "mambatrack_ros.node", "--ros-args", "-p", bad, "-r", "__node:=mambatrack_bad"],
                           tmp_path / f"bad_{name}.log")
        proc.proc.wait(120)
        assert proc.stop() == 1
        assert "cannot start" in proc.log_text() and f"parameter {name}" in proc.log_text()


def test_sigint_shuts_down_cleanly(harness):
    assert harness.proc.stop() == 0
    log = harness.proc.log_text()
    assert "mambatrack stopped" in log and "Traceback" not in log
