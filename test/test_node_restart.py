"""A node killed with SIGKILL mid-stream and started again while ``mambatrack-play`` keeps publishing: the new
node picks up the stream and the latched prompt, and the dead node's shared-memory segment is removed."""
from __future__ import annotations

import os
import signal
from pathlib import Path

from ros_helpers import NodeProcess, RosClient, moving_square, wait_until
from vision_msgs.msg import Detection2DArray

from mambatrack_ros.bag import topics as T
from mambatrack_ros.bag.tracking_bag import write_tracking_bag
from mambatrack_ros.node.shm import SHM_DIR
from msg_adapters import stamp_ns

NODE = ["-m", "mambatrack_ros.node", "--ros-args", "-r", "image:=/camera/image", "-r", "detections:=/detections",
        "-r", "prompt:=/prompt", "-r", "init_roi:=/init_roi", "-p", "device:=cpu", "-p", "enhance_mode:=never",
        "-p", "image_reliability:=reliable", "-p", "score_threshold:=0.0"]


def _segments() -> set[str]:
    return {name for name in os.listdir(SHM_DIR) if name.startswith("fastrtps_") and name.endswith("_el")
            and "port" not in name} if SHM_DIR.is_dir() else set()


def test_sigkill_and_restart_mid_stream(tmp_path: Path):
    write_tracking_bag(tmp_path / "in", [moving_square(i % 40) for i in range(300)], 10.0, prompt="yellow box",
                       init_box=(60.0, 100.0, 40.0, 40.0))
    before = _segments()
    with RosClient("restart_test") as client:
        detections = client.collect(Detection2DArray, T.DETECTIONS, 10, maxlen=5000)
        first = NodeProcess(NODE, tmp_path / "first.log")
        first.wait_for_log(r"mambatrack ready", timeout=120)
        player = NodeProcess(["-m", "mambatrack_ros.bag.play", str(tmp_path / "in"), "--wait-subscribers", "20"],
                             tmp_path / "play.log")
        with player:
            wait_until(lambda: any(m.detections for m in detections.messages), 60, what="the first node tracking")
            theirs = _segments() - before  # this run's participants, the first node's among them
            first.stop(signal.SIGKILL)
            assert first.proc.returncode == -signal.SIGKILL
            detections.clear()
            second = NodeProcess(NODE, tmp_path / "second.log")
            with second:
                second.wait_for_log(r"mambatrack ready", timeout=120)
                second.wait_for_log(r"prompt set: 'yellow box'", timeout=30)  # latched by the player
                mark = detections.total
                wait_until(lambda: detections.total > mark + 5, 60, what="the second node's detections")
                assert player.running, "the player kept publishing across the restart"
                dead = {name for name in theirs if not (SHM_DIR / name).exists()}
                assert "removed" in second.log_text() and dead, second.log_text()
                assert second.stop() == 0
            player.stop()
    stamps = [stamp_ns(m.header) for m in detections.messages]
    assert stamps == sorted(stamps), "one node's outputs, in stream order"
