"""What mambatrack-play and mambatrack-record do with awkward input: a bare ``--remap FROM:=TO``, a recorded
/clock, topics it cannot play or with nothing to play, sim time that stands still, and bad numbers (one line on
stderr, never a traceback). Real DDS between processes and in-process nodes, real bags."""
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from ros_helpers import REPO, NodeProcess, RosClient, moving_square, wait_until
from rosbags.typesys import get_types_from_msg
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, RegionOfInterest
from std_msgs.msg import String

from mambatrack_ros.bag import topics as T
from mambatrack_ros.bag.io import BagError, BagReader, BagWriter, typestore
from mambatrack_ros.bag.play import BagPlayer
from mambatrack_ros.bag.record import BagRecorder
from mambatrack_ros.bag.tracking_bag import frame_stamp
from msg_adapters import box_to_roi, frame_of, make_clock, make_header, make_string, rgb_to_image, stamp_ns

ROI = (60.0, 100.0, 40.0, 40.0)
STAMPS = [frame_stamp(i, 10.0) for i in range(3)]
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
CUSTOM_TYPE = "test_drone_msgs/msg/FlightState"
"""A type with a definition for the bag but no Python class here, as a user's own package."""


def _bag(path: Path, extra: dict[str, str] | None = None, messages: Sequence[tuple[str, int, bytes]] = ()) -> Path:
    """Three 10 fps frames and a prompt, plus the ``extra`` topics (name: type) and their ``messages``
    (topic, record ns, CDR bytes); a topic without messages stays empty."""
    base = [(T.PROMPT, STAMPS[0] - 1, serialize_message(make_string("box")))]
    base += [(T.IMAGE, s, serialize_message(rgb_to_image(moving_square(i), make_header(s))))
             for i, s in enumerate(STAMPS)]
    with BagWriter(path) as bag:
        for topic, msgtype in {T.PROMPT: T.STRING_TYPE, T.IMAGE: T.IMAGE_TYPE, **(extra or {})}.items():
            bag.add_topic(topic, msgtype)
        for topic, stamp, raw in sorted([*base, *messages], key=lambda m: m[1]):
            bag.write_raw(topic, stamp, raw)
    return path


def _custom_message() -> bytes:
    """CDR bytes of a CUSTOM_TYPE message; registers its definition, which the bag needs (rclpy has no class)."""
    store = typestore()
    store.register(get_types_from_msg("float64 altitude\n", CUSTOM_TYPE))
    cls = store.types[CUSTOM_TYPE]
    return store.serialize_cdr(cls(altitude=12.5), CUSTOM_TYPE)


def _run(module: str, *args: str) -> subprocess.CompletedProcess:
    """A command run to its end (20 s at most: one that hangs fails here)."""
    return subprocess.run([sys.executable, "-m", f"mambatrack_ros.bag.{module}", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=20)


def test_play_takes_a_bare_remap_and_keeps_the_ros_args(tmp_path):
    """``--remap FROM:=TO`` as the README writes it (rcl used to swallow the FROM:=TO word), next to real
    ``--ros-args``."""
    _bag(tmp_path / "in")
    with RosClient("remap_test") as client:
        frames = client.collect(Image, "/cam")
        player = NodeProcess(["-m", "mambatrack_ros.bag.play", str(tmp_path / "in"), "--remap", "/camera/image:=/cam",
                              "--topics", T.IMAGE, "--wait-subscribers", "20", "--linger", "2",
                              "--ros-args", "-r", "__node:=remapped_player"], tmp_path / "play.log")
        with player:
            wait_until(lambda: [p.node_name for p in client.node.get_publishers_info_by_topic("/cam")]
                       == ["remapped_player"], 20, what="the player's /cam publisher, under its --ros-args name")
            assert client.node.count_publishers(T.IMAGE) == 0
            player.proc.wait(30)
            assert player.proc.returncode == 0, player.log_text()
        frames.wait_for(lambda m: stamp_ns(m.header) == STAMPS[-1], 10, what="the last frame on /cam")
        got = [frame_of(m) for m in frames.messages]
    assert len(got) == 3 and all(np.array_equal(f, moving_square(i)) for i, f in enumerate(got))


def test_player_skips_a_recorded_clock_while_it_publishes_its_own(tmp_path, caplog):
    """A bag recorded with --all while a player ran holds that player's /clock; playing it next to ours would
    send ROS time back and forth."""
    recorded = [("/clock", s + 5_000_000, serialize_message(make_clock(s - 10**10))) for s in STAMPS]
    _bag(tmp_path / "in", {"/clock": "rosgraph_msgs/msg/Clock"}, recorded)
    with RosClient("recorded_clock_test") as client, BagReader(tmp_path / "in") as reader:
        ticks = client.collect(Clock, "/clock", maxlen=5000)
        player = BagPlayer(client.node, reader, clock_hz=100.0)
        wait_until(lambda: client.node.count_subscribers("/clock") > 0, 15, what="the /clock subscriber")
        stats = player.play()
        ticks.wait_for(lambda m: stamp_ns(m.clock) == STAMPS[-1], 15, what="the clock at the last frame")
        values = [stamp_ns(m.clock) for m in ticks.messages]
        assert "/clock" in BagPlayer(client.node, reader, clock=False).topics, "--no-clock plays the recorded one"
    assert stats.published == {T.PROMPT: 1, T.IMAGE: 3}
    assert len(values) > 10 and all(np.diff(values) >= 0), "the clock must not go back"
    warnings = [r.getMessage() for r in caplog.records if "not played" in r.getMessage()]
    assert len(warnings) == 1 and warnings[0].startswith("/clock not played: the player publishes its own /clock")


def test_player_skips_a_topic_without_a_python_class_and_plays_the_rest(tmp_path, caplog):
    """As ros2 bag play: one warning for the topic, the rest plays; an error only when nothing is left."""
    raw = _custom_message()
    _bag(tmp_path / "in", {"/flight_state": CUSTOM_TYPE}, [("/flight_state", s + 1, raw) for s in STAMPS])
    with RosClient("custom_type_test") as client, BagReader(tmp_path / "in") as reader:
        stats = BagPlayer(client.node, reader, clock=False, rate=10.0).play()
        with pytest.raises(BagError, match=r"nothing to play, no messages on a playable topic of /flight_state"):
            BagPlayer(client.node, reader, topics=["/flight_state"])
    assert stats.published == {T.PROMPT: 1, T.IMAGE: 3}
    warnings = [r.getMessage() for r in caplog.records if "not played" in r.getMessage()]
    assert warnings == [f"/flight_state not played: message type {CUSTOM_TYPE!r} has no Python class in this "
                        "environment (No module named 'test_drone_msgs')"] * 2


def test_recorder_on_sim_time_subscribes_from_the_first_clock_even_while_it_stands_still(tmp_path):
    """Nothing is subscribed before the first /clock (the message would be stamped 0, the bag would start in
    1970); after it, a topic that appears while sim time stands still (a paused simulation, a player waiting
    for its subscribers) is still found: the look for topics runs on the steady clock."""
    sim_ns = STAMPS[0]
    with RosClient("sim_time_publisher") as pub_side, RosClient("sim_time_recorder") as rec:
        rec.node.set_parameters([Parameter("use_sim_time", value=True)])
        recorder = BagRecorder(rec.node, tmp_path / "rec", [T.PROMPT, T.ROI])
        pub_side.publisher(String, T.PROMPT, LATCHED).publish(make_string("box"))
        pub_side.wait_for_publishers(T.PROMPT)
        time.sleep(0.6)  # three looks for topics
        assert recorder.subscribed == [], "subscribed before the first /clock"
        clock = pub_side.publisher(Clock, "/clock", 10)
        # the same time again and again (until the recorder's time source has matched): it never advances
        wait_until(lambda: clock.publish(make_clock(sim_ns)) or recorder.subscribed == [T.PROMPT], 15,
                   what="the prompt subscribed after the first /clock")
        pub_side.publisher(RegionOfInterest, T.ROI, LATCHED).publish(box_to_roi(ROI))
        wait_until(lambda: recorder.counts == {T.PROMPT: 1, T.ROI: 1}, 15,
                   what="the ROI that appeared while sim time stood still, recorded")
        rec.executor.shutdown(timeout_sec=2.0)
        recorder.close()
    with BagReader(tmp_path / "rec") as r:
        assert [(m.topic, m.stamp_ns) for m in r.messages()] == [(T.PROMPT, sim_ns), (T.ROI, sim_ns)]


@pytest.mark.parametrize("module, args, code, error", [
    ("play", ["--rate", "inf"], 2, "argument -r/--rate: expected a finite number > 0, got 'inf'"),
    ("play", ["--lead", "inf"], 2, "argument --lead: expected a finite number >= 0, got 'inf'"),
    ("play", ["--topics", T.ROI, "--loop"], 1, "nothing to play, no messages on a playable topic of /init_roi"),
    ("play", ["--remap", "/camera/imag:=/cam"], 1, "has no topic /camera/imag; it has: /camera/image"),
    ("record", ["/x", "-d", "-5"], 2, "argument -d/--duration: expected a finite number > 0, got '-5'"),
    ("record", ["/x", "-d", "nan"], 2, "argument -d/--duration: expected a finite number > 0, got 'nan'"),
])
def test_a_user_mistake_is_one_line_on_stderr(tmp_path, module, args, code, error):
    """Said before anything runs, as ``mambatrack-X: error: ...``; an empty topic with --loop used to spin
    at 100 % CPU for ever, inf and nan went on to a traceback or to recording nothing."""
    if module == "play":
        args = [str(_bag(tmp_path / "in", {T.ROI: T.ROI_TYPE})), *args]
    else:
        args = [*args, "-o", str(tmp_path / "rec")]
    done = _run(module, *args)
    assert done.returncode == code, done.stderr
    assert "Traceback" not in done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith(f"mambatrack-{module}: error: ") and error in last, done.stderr
    assert not (tmp_path / "rec").exists()
