"""``mambatrack_lifecycle_node`` driven by a manager in this process over the standard lifecycle services.

The walk: unconfigured -> (activate before configure is refused; a bad checkpoint, CUDA asked for without
CUDA: configure fails, the node stays unconfigured and alive) -> inactive -> active -> inactive -> unconfigured
-> finalized, with detections only while active, and a clean exit after shutdown.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest
import torch
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_helpers import NodeProcess, RosClient, moving_square, wait_until
from sensor_msgs.msg import Image, RegionOfInterest
from vision_msgs.msg import Detection2DArray

from msg_adapters import box_to_roi, make_header, rgb_to_image, stamp_ns

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
ENTRY_POINT = Path(sys.executable).parent / "mambatrack_lifecycle_node"


class Manager:
    """What a lifecycle manager does: ask for transitions and read the state, through the node's services."""

    def __init__(self, client: RosClient) -> None:
        self.client = client

    def state(self, timeout: float = 15.0) -> int:
        return self.client.call(GetState, "/mambatrack/get_state", GetState.Request(),
                                timeout=timeout).current_state.id

    def first_state(self, attempts: int = 8) -> int:
        """The state at first contact. Right after discovery a reply can be lost before the reply path is
        matched (``wait_for_service`` sees only the request side), so the idempotent GetState is asked again."""
        for _ in range(attempts - 1):
            try:
                return self.state(timeout=2.0)
            except AssertionError:
                continue
        return self.state()

    def change(self, transition: int) -> bool:
        request = ChangeState.Request(transition=Transition(id=transition))
        return self.client.call(ChangeState, "/mambatrack/change_state", request, timeout=120).success

    def set_string(self, name: str, value: str) -> bool:
        request = SetParameters.Request(parameters=[ParameterMsg(name=name, value=ParameterValue(
            type=ParameterType.PARAMETER_STRING, string_value=value))])
        return self.client.call(SetParameters, "/mambatrack/set_parameters", request).results[0].successful


def _frames(camera, detections, seconds: float) -> tuple[set[int], list[Detection2DArray]]:
    """Publish frames for ``seconds``; the stamps sent and the detections that came back for them."""
    sent: set[int] = set()
    end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < end:
        stamp = time.time_ns()
        sent.add(stamp)
        camera.publish(rgb_to_image(moving_square(i % 40), make_header(stamp, "camera")))
        i += 1
        time.sleep(0.05)
    time.sleep(1.0)
    return sent, [m for m in detections.messages if stamp_ns(m.header) in sent]


@pytest.mark.skipif(not ENTRY_POINT.exists(), reason=f"{ENTRY_POINT} not installed (pip install -e .)")
def test_lifecycle_walk_with_detections_only_while_active(tmp_path):
    proc = NodeProcess([str(ENTRY_POINT), "--ros-args", "-p", "checkpoint:=/nonexistent/model.pt",
                        "-p", "device:=cpu", "-p", "score_threshold:=0.0", "-p", "image_reliability:=reliable",
                        "-p", "enhance_mode:=never", "-p", "score_treshold:=0.9"], tmp_path / "node.log")
    with proc, RosClient("lifecycle_manager") as client:
        manager = Manager(client)
        camera = client.publisher(Image, "image", RELIABLE)
        roi = client.publisher(RegionOfInterest, "init_roi", RELIABLE)
        detections = client.collect(Detection2DArray, "detections", RELIABLE, maxlen=2000)
        assert manager.first_state() == State.PRIMARY_STATE_UNCONFIGURED
        proc.wait_for_log(r"parameter 'score_treshold' is not one of this node's, so it is ignored; did you mean "
                          r"'score_threshold'\?", 10)
        assert not manager.change(Transition.TRANSITION_ACTIVATE), "activate before configure is refused"
        proc.wait_for_log(r"lifecycle transition id 3 refused in state unconfigured", 10)
        assert manager.state() == State.PRIMARY_STATE_UNCONFIGURED and proc.running

        assert not manager.change(Transition.TRANSITION_CONFIGURE)  # the checkpoint does not exist
        proc.wait_for_log(r"configure failed, still unconfigured: .*/nonexistent/model.pt", 10)
        assert manager.state() == State.PRIMARY_STATE_UNCONFIGURED and proc.running
        assert manager.set_string("checkpoint", "tiny")
        if not torch.cuda.is_available():
            assert manager.set_string("device", "cuda")
            assert not manager.change(Transition.TRANSITION_CONFIGURE)
            proc.wait_for_log(r"configure failed, still unconfigured: .*(CUDA|cuda)", 10)
            assert manager.state() == State.PRIMARY_STATE_UNCONFIGURED and proc.running
            assert manager.set_string("device", "cpu")

        assert manager.change(Transition.TRANSITION_CONFIGURE)
        assert manager.state() == State.PRIMARY_STATE_INACTIVE
        assert client.node.count_publishers("/detections") == 0, "inactive: no outputs"

        assert manager.change(Transition.TRANSITION_ACTIVATE)
        assert manager.state() == State.PRIMARY_STATE_ACTIVE
        client.wait_for_subscribers(camera)
        client.wait_for_subscribers(roi)
        roi.publish(box_to_roi((60.0, 100.0, 40.0, 40.0)))
        _, got = _frames(camera, detections, 2.0)
        assert got and any(m.detections for m in got), "active: frames are tracked"

        assert manager.change(Transition.TRANSITION_DEACTIVATE)
        assert manager.state() == State.PRIMARY_STATE_INACTIVE
        wait_until(lambda: camera.get_subscription_count() == 0, 10, what="the image subscription gone")
        _, got = _frames(camera, detections, 1.5)
        assert not got, "inactive: no frame processed or published"

        mark = proc.mark()
        assert manager.change(Transition.TRANSITION_ACTIVATE)  # the model was kept: activation is quick
        proc.wait_for_log(r"mambatrack ready: .*track 1 goes on", 10, start=mark)
        client.wait_for_subscribers(camera)
        _, got = _frames(camera, detections, 1.5)
        assert got, "active again: frames are processed"
        assert manager.change(Transition.TRANSITION_DEACTIVATE)

        assert manager.change(Transition.TRANSITION_CLEANUP)
        assert manager.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert manager.change(Transition.TRANSITION_CONFIGURE) and manager.change(Transition.TRANSITION_ACTIVATE)
        client.wait_for_subscribers(camera)
        roi.publish(box_to_roi((60.0, 100.0, 40.0, 40.0)))
        _, got = _frames(camera, detections, 2.0)
        ids = {d.id for m in got for d in m.detections}
        assert ids == {"2"}, f"track ids go on after cleanup and configure: {ids}"
        assert manager.change(Transition.TRANSITION_DEACTIVATE) and manager.change(Transition.TRANSITION_CLEANUP)
        assert manager.change(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        proc.proc.wait(30)
    assert proc.proc.returncode == 0
    log = proc.log_text()
    errors = [line for line in log.splitlines() if "[ERROR]" in line or "[FATAL]" in line]
    assert "Traceback" not in log and all("configure failed" in line for line in errors), log
    assert "mambatrack stopped" in log
