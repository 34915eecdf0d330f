"""SIGINT / SIGTERM at any moment stop the node with rc 0, no traceback, one INFO line saying so; bad command
lines get one line and rc 2.

Each run is a real node process (the committed tiny weights, small frames) stopped at one of four moments:
while loading (before it is ready), idle (ready, no images), tracking (frames flowing, detections coming
back), and the lifecycle node waiting unconfigured. Before the fix, stopping while tracking logged
"publisher's context is invalid" and some runs ended with rc 1 from the executor.
"""
from __future__ import annotations

import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import REPO, NodeProcess, RosClient, moving_square, wait_until
from sensor_msgs.msg import Image, RegionOfInterest
from vision_msgs.msg import Detection2DArray

from msg_adapters import box_to_roi, make_header, rgb_to_image

RELIABLE = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
NODE_ARGS = ["-m", "mambatrack_ros.node", "--ros-args", "-p", "device:=cpu", "-p", "score_threshold:=0.0",
             "-p", "image_reliability:=reliable", "-p", "enhance_mode:=never"]
# (moment, signal) for 22 runs: every moment with both signals; "managed": the lifecycle node, unconfigured
RUNS = [(moment, sig) for moment, n in (("loading", 6), ("idle", 6), ("tracking", 8), ("managed", 2))
        for sig in (signal.SIGINT, signal.SIGTERM) for _ in range(n // 2)]


class Camera:
    """Publishes a ROI, then small frames at 30 Hz from a thread, until stopped."""

    def __init__(self, client: RosClient) -> None:
        self.client = client
        self.image = client.publisher(Image, "image", RELIABLE)
        self.roi = client.publisher(RegionOfInterest, "init_roi", RELIABLE)
        self.detections = client.collect(Detection2DArray, "detections", RELIABLE, maxlen=100)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        i = 0
        while not self._stop.wait(1 / 30):
            if i % 10 == 0 and not any(m.detections for m in self.detections.messages):
                self.roi.publish(box_to_roi((60.0, 100.0, 40.0, 40.0)))  # again until it has reached the node
            self.image.publish(rgb_to_image(moving_square(i % 40), make_header(time.time_ns(), "camera")))
            i += 1

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)


def _catches_sigterm(pid: int) -> bool:
    """Whether the process has a handler for SIGTERM (SigCgt in /proc): the node's main has started."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    return False


@pytest.fixture(scope="module")
def camera():
    with RosClient("stops_test") as client:
        yield Camera(client)


def test_signals_at_any_moment_stop_cleanly(tmp_path, camera):
    rng = random.Random(15)
    failures = []
    started = time.monotonic()
    for k, (moment, sig) in enumerate(RUNS):
        args = NODE_ARGS[:2] + ["--lifecycle"] + NODE_ARGS[2:] if moment == "managed" else NODE_ARGS
        proc = NodeProcess(args, tmp_path / f"run{k}.log")
        try:
            if moment == "loading":  # from the moment our handler is in place (before it, Python is still starting)
                wait_until(lambda: _catches_sigterm(proc.proc.pid), 60, interval=0.01, what="the signal handlers")
                time.sleep(rng.uniform(0.0, 1.2))
            elif moment == "managed":
                wait_until(lambda: ("/mambatrack/get_state", ["lifecycle_msgs/srv/GetState"]) in
                           camera.client.node.get_service_names_and_types(), 60, what="the lifecycle services")
            else:
                proc.wait_for_log(r"mambatrack ready", timeout=120)
            if moment == "tracking":
                camera.detections.clear()
                camera.start()
                camera.detections.wait_for(lambda m: len(m.detections) == 1, 60, what="a tracked frame")
                time.sleep(rng.uniform(0.0, 0.3))
            mark = proc.mark()
            rc = proc.stop(sig, timeout=20)
        finally:
            camera.stop()
            proc.stop(signal.SIGKILL)
        log = proc.log_text()
        after = proc.log_text(mark)
        problems = [what for what, bad in (
            (f"rc {rc}", rc != 0), ("a traceback", "Traceback" in log),
            ("an error line", re.search(r"\[(ERROR|FATAL)\]", log) is not None),
            ("not one INFO line after the signal, saying it stopped", [
                line.endswith(("mambatrack stopped", "mambatrack stopped while starting"))
                for line in re.findall(r"\[INFO\][^\n]*", after)] != [True])) if bad]
        if problems:
            failures.append(f"run {k} ({moment}, {signal.Signals(sig).name}): {', '.join(problems)}\n{log[-2000:]}")
    print(f"\n{len(RUNS)} stops in {time.monotonic() - started:.0f} s")
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize("args,text", [
    (["--ros-args", "--params-file", "/nonexistent/mambatrack.yaml"],
     "params file /nonexistent/mambatrack.yaml not found"),
    (["--no-such-option"], "unrecognized arguments: --no-such-option"),
    (["--ros-args", "--no-such-ros-option"], "unknown or invalid ROS arguments"),
])
def test_bad_command_line_gets_one_line_and_rc_2(tmp_path, args, text):
    proc = NodeProcess(["-m", "mambatrack_ros.node", *args], tmp_path / "bad.log", cwd=REPO)
    proc.proc.wait(60)
    assert proc.stop() == 2
    lines = [line for line in proc.log_text().splitlines() if line.strip()]
    assert any(text in line for line in lines), lines
    assert "Traceback" not in proc.log_text() and len(lines) == 1, lines


HELD_SIGNAL = """
import os, signal, time
from mambatrack_ros.node.__main__ import Interrupted, StopSignal
stop = StopSignal()
try:
    with stop.held():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)  # the handler runs here, in the held block
        print("held to the end")
except Interrupted:
    print("interrupted after it")
"""


def test_a_signal_in_a_held_import_takes_effect_at_its_end():
    """A signal that lands in torch's import must not raise inside it (that aborted the node, rc -6, in one of
    the loading runs above), yet still stop the start right after it."""
    out = subprocess.run([sys.executable, "-c", HELD_SIGNAL], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["held to the end", "interrupted after it"], out.stdout
