"""A node start compiles nothing: the scan kernel was built at install, whatever PATH and the torch cache say.

The node runs in its own process with a fresh, absent TORCH_EXTENSIONS_DIR and a PATH whose first entry holds
a `ninja`, `c++`, `g++`, `cc` and `gcc` that only record being run (and fail), once with the venv's bin on
PATH and once without it. It must start, run the enhancer and the tracker on the first frames (every Mamba
block goes through the scan), never start a compiler, never fall back to the reference scan, and be quick.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from ros_helpers import NodeProcess, RosClient, moving_square, random_checkpoint
from sensor_msgs.msg import Image
from vision_msgs.msg import Detection2DArray

from msg_adapters import make_header, rgb_to_image

TOOLS = ("ninja", "c++", "g++", "cc", "gcc")
READY_S = 30.0  # generous for a loaded 2-core machine; an in-node kernel build alone took 20-40 s
RELIABLE = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)


def _trap_tools(folder: Path, calls: Path) -> None:
    folder.mkdir()
    for tool in TOOLS:
        script = folder / tool
        script.write_text(f"#!/bin/sh\necho \"{tool} $*\" >> '{calls}'\nexit 1\n")
        script.chmod(0o755)


@pytest.mark.parametrize("venv_bin_on_path", [True, False], ids=["venv-bin", "no-venv-bin"])
def test_node_start_compiles_nothing_and_uses_the_installed_kernel(tmp_path, venv_bin_on_path):
    calls, ext_dir, trap = tmp_path / "compiler_calls.txt", tmp_path / "torch_extensions", tmp_path / "trap"
    _trap_tools(trap, calls)
    venv_bin = str(Path(sys.executable).parent)
    rest = [p for p in os.environ.get("PATH", "").split(os.pathsep) if p and p != venv_bin]
    path = [str(trap)] + ([venv_bin] if venv_bin_on_path else []) + rest
    ckpt = random_checkpoint(tmp_path)
    env = {"PATH": os.pathsep.join(path), "TORCH_EXTENSIONS_DIR": str(ext_dir), "MAMBATRACK_SCAN": "auto"}
    started = time.monotonic()
    node = NodeProcess(["-m", "mambatrack_ros.node", "--ros-args", "-p", f"checkpoint:={ckpt}", "-p", "device:=cpu",
                        "-p", "enhance_mode:=always", "-p", "score_threshold:=0.0",
                        "-p", "initial_roi:=[60.0, 100.0, 40.0, 40.0]"], tmp_path / "node.log",
                       env=env)
    with node, RosClient("startup_test") as client:
        node.wait_for_log(r"mambatrack ready", timeout=READY_S)
        ready_s = time.monotonic() - started
        camera = client.publisher(Image, "image", RELIABLE)
        detections = client.collect(Detection2DArray, "detections", RELIABLE)
        client.wait_for_subscribers(camera)
        client.wait_for_publishers("detections")
        deadline = time.monotonic() + READY_S
        frame = 0
        while not any(d.detections for d in detections.messages):  # the start frame, then tracked ones
            assert time.monotonic() < deadline, f"no tracked detection in {READY_S} s\n{node.log_text()[-3000:]}"
            frame += 1
            camera.publish(rgb_to_image(moving_square(frame % 40), make_header(time.time_ns(), "camera")))
            time.sleep(0.2)
        first_track_s = time.monotonic() - started
    log = node.log_text()
    assert not calls.exists(), f"a build tool ran at node start: {calls.read_text()}"
    assert not ext_dir.exists(), "torch's extension cache was created at node start"
    assert "fast selective scan unavailable" not in log, log[-3000:]
    assert first_track_s < READY_S, f"start to first tracked frame took {first_track_s:.1f} s"
    print(f"start to ready {ready_s:.1f} s, to the first tracked frame {first_track_s:.1f} s")
