"""The player drives the live node in another process over real DDS; the recorder captures its detections;
the recorder command records what the player publishes."""
import threading
import time

import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from ros_helpers import NodeProcess, RosClient, moving_square, random_checkpoint, wait_until
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import RegionOfInterest
from vision_msgs.msg import Detection2DArray

from mambatrack_ros.bag import topics as T
from mambatrack_ros.bag.io import BagReader
from mambatrack_ros.bag.play import BagPlayer
from mambatrack_ros.bag.record import BagRecorder
from mambatrack_ros.bag.tracking_bag import write_tracking_bag
from msg_adapters import frame_of, stamp_ns
from msg_adapters.detections import detections_to_tracks

ROI = (60.0, 100.0, 40.0, 40.0)


def _bag(path, frames: int = 4):
    write_tracking_bag(path, [moving_square(i) for i in range(frames)], 10.0, prompt="yellow box", init_box=ROI)
    with BagReader(path) as r:
        return [stamp_ns(r.decode(m).header) for m in r.messages([T.IMAGE])]


def test_player_drives_the_node_and_recorder_captures_detections(tmp_path):
    stamps = _bag(tmp_path / "in")
    ckpt = random_checkpoint(tmp_path)
    node = NodeProcess(["-m", "mambatrack_ros.node", "--ros-args", "-r", "image:=/camera/image",
                        "-p", f"checkpoint:={ckpt}", "-p", "device:=cpu", "-p", "enhance_mode:=never",
                        "-p", "image_reliability:=reliable", "-p", "score_threshold:=0.0"], tmp_path / "node.log")
    seen: list[int] = []
    lock = threading.Lock()

    def on_message(topic: str, record_ns: int, raw: bytes) -> None:
        with lock:
            seen.append(stamp_ns(deserialize_message(raw, Detection2DArray).header))

    with node, RosClient("bag_live_test") as client:
        node.wait_for_log(r"mambatrack ready", timeout=180)
        recorder = BagRecorder(client.node, tmp_path / "out", [T.DETECTIONS], on_message=on_message)
        wait_until(lambda: T.DETECTIONS in recorder.subscribed, 30, what="recorder subscribed to /detections")
        player = NodeProcess(["-m", "mambatrack_ros.bag.play", str(tmp_path / "in"), "--topics", T.IMAGE, T.PROMPT,
                              T.ROI, "--wait-subscribers", "20", "--wait-topics", T.IMAGE, T.PROMPT, T.ROI],
                             tmp_path / "play.log")
        with player:
            player.proc.wait(60)
            assert player.proc.returncode == 0, player.log_text()
        # Newest wins in the node's mailbox: frames may be dropped, but the last one is always processed.
        wait_until(lambda: stamps[-1] in seen, 120, what="the detections of the last frame")
        client.executor.shutdown(timeout_sec=2.0)
        recorder.close()
    assert "played 6 messages" in player.log_text()
    assert "prompt set: 'yellow box'" in node.log_text()
    with BagReader(tmp_path / "out") as r:
        got = [r.decode(m) for m in r.messages([T.DETECTIONS])]
    assert got and {stamp_ns(d.header) for d in got} <= set(stamps)
    first = detections_to_tracks(got[0])
    assert first and first[0].box == ROI, "the ROI started the track (on the first frame the node took)"


@pytest.mark.parametrize("lead_s", [0.0, 0.4])
def test_player_sends_the_roi_a_lead_ahead_of_the_first_image(tmp_path, lead_s):
    """A ROI recorded with the first frame goes out lead_s before it: a new reader may get it late.
    /clock holds meanwhile: it never goes back."""
    _bag(tmp_path / "in", frames=3)
    sent: list[tuple[str, int, int]] = []
    with RosClient("bag_lead_test") as client, BagReader(tmp_path / "in") as reader:
        clock = client.collect(Clock, "/clock")
        player = BagPlayer(client.node, reader, topics=[T.ROI, T.IMAGE], clock_hz=100.0, lead_s=lead_s)
        wait_until(lambda: client.node.count_subscribers("/clock") > 0, 15, what="the /clock subscriber")
        player.play(lambda msg, wall_ns: sent.append((msg.topic, wall_ns, msg.stamp_ns)))
        clock.wait_for(lambda m: stamp_ns(m.clock) == sent[-1][2], 15, what="the clock at the last frame")
        ticks = [stamp_ns(m.clock) for m in clock.messages]
    assert [topic for topic, _, _ in sent] == [T.ROI, T.IMAGE, T.IMAGE, T.IMAGE]
    assert len(ticks) > 10 and all(np.diff(ticks) >= 0), "the clock must not go back"
    gaps = np.diff([wall for _, wall, _ in sent]) / 1e9
    assert lead_s <= gaps[0] < lead_s + 0.1, gaps
    assert np.allclose(gaps[1:], 0.1, atol=0.05), "the frames keep their rate after the lead"


@pytest.mark.parametrize("sim_time", [False, True])
def test_record_command_records_the_player(tmp_path, sim_time):
    """On sim time the recorder subscribes from the first /clock on: the player, waiting for it, holds the
    clock at the bag's start meanwhile; the record times are then bag times."""
    _bag(tmp_path / "in", frames=3)
    rec = NodeProcess(["-m", "mambatrack_ros.bag.record", T.IMAGE, T.PROMPT, "/clock", "-o",
                       str(tmp_path / "rec"), "--storage", "sqlite3", *(["--use-sim-time"] if sim_time else [])],
                      tmp_path / "rec.log")
    with rec:
        rec.wait_for_log(r"recording /camera/image /prompt /clock to", 60)
        # The player waits until the recorder has subscribed to each of its topics, then plays.
        player = NodeProcess(["-m", "mambatrack_ros.bag.play", str(tmp_path / "in"), "--rate", "2",
                              "--wait-subscribers", "20"], tmp_path / "play.log")
        with player:
            player.proc.wait(60)
        assert rec.stop() == 0, rec.log_text()
    assert "recorded" in rec.log_text() and "no subscriber" not in player.log_text()
    with BagReader(tmp_path / "in") as r:
        bag_times = (r.start_ns, r.end_ns)
    with BagReader(tmp_path / "rec") as r:
        assert r.counts[T.IMAGE] == 3 and r.counts[T.PROMPT] == 1 and r.counts["/clock"] >= 3
        frames = [frame_of(r.decode(m)) for m in r.messages([T.IMAGE])]
        on_bag_time = bag_times[0] <= r.start_ns and r.end_ns <= bag_times[1]
    assert all(np.array_equal(f, moving_square(i)) for i, f in enumerate(frames))
    assert on_bag_time == sim_time


def test_recorder_started_first_gets_the_latched_roi(tmp_path):
    """The node's init_roi subscription puts the topic on the graph before the player exists; the recorder
    must still subscribe like the (latched) publisher, or it misses the ROI the player sends as it starts."""
    _bag(tmp_path / "in", frames=1)
    with RosClient("roi_reader") as node_side, RosClient("recorder") as rec:
        node_side.collect(RegionOfInterest, T.ROI, 10)  # volatile, as the node's
        recorder = BagRecorder(rec.node, tmp_path / "rec", [T.ROI])
        wait_until(lambda: T.ROI in dict(rec.node.get_topic_names_and_types()), 15, what="the ROI topic on the graph")
        time.sleep(1.0)  # several discovery periods of the recorder
        player = NodeProcess(["-m", "mambatrack_ros.bag.play", str(tmp_path / "in"), "--topics", T.ROI,
                              "--linger", "3"], tmp_path / "play.log")
        with player:
            player.proc.wait(60)
        wait_until(lambda: recorder.counts.get(T.ROI) == 1, 10, what="the latched ROI recorded")
        rec.executor.shutdown(timeout_sec=2.0)
        recorder.close()
    with BagReader(tmp_path / "rec") as r:
        assert r.counts[T.ROI] == 1


def test_player_loop_sends_the_clock_back_to_the_bag_start(tmp_path):
    _bag(tmp_path / "in", frames=2)
    with RosClient("loop_test") as client:
        clock = client.collect(Clock, "/clock", maxlen=5000)
        player = NodeProcess(["-m", "mambatrack_ros.bag.play", str(tmp_path / "in"), "--loop", "--rate", "4",
                              "--lead", "0"], tmp_path / "play.log")
        with player:
            def went_back() -> bool:
                ticks = [stamp_ns(m.clock) for m in clock.messages]
                return any(b < a for a, b in zip(ticks, ticks[1:]))
            wait_until(went_back, 30, what="/clock going back at the start of the second pass")
            assert player.stop() == 0, player.log_text()
    assert "in a loop" in player.log_text()


def test_player_warns_once_per_topic_about_frames_larger_than_the_shm_segment(tmp_path, monkeypatch, caplog):
    _bag(tmp_path / "in", frames=3)  # 320x240 rgb8: 230 kB a frame
    profile = tmp_path / "small_shm.xml"
    profile.write_text("<dds><profiles><transport_descriptors><transport_descriptor><transport_id>s</transport_id>"
                       "<type>SHM</type><segment_size>100000</segment_size></transport_descriptor>"
                       "</transport_descriptors></profiles></dds>")
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", str(profile))  # read by the player's check only
    with RosClient("oversize_test") as client, BagReader(tmp_path / "in") as reader:
        BagPlayer(client.node, reader, topics=[T.IMAGE, T.PROMPT], clock=False, rate=10.0).play()
    warnings = [r.getMessage() for r in caplog.records if "shared-memory segment" in r.getMessage()]
    assert len(warnings) == 1 and warnings[0].startswith(f"{T.IMAGE}: a 230") and "100000-byte" in warnings[0]
    assert str(profile) in warnings[0]
