"""launch/mambatrack.launch.py: its arguments and install entries always; a real launch where launch_ros is
installed (a ROS install: the PyPI wheels have no launch, so it skips there)."""
from __future__ import annotations

import ast
import importlib.util
import threading
import time
import xml.etree.ElementTree as ET

import pytest
from ros_helpers import REPO, RosClient, wait_until

LAUNCH_FILE = REPO / "launch" / "mambatrack.launch.py"
ARGUMENTS = {"namespace", "image_topic", "params_file", "use_sim_time", "checkpoint", "lifecycle", "autostart"}


def _declared_arguments() -> set[str]:
    tree = ast.parse(LAUNCH_FILE.read_text())
    return {call.args[0].value for call in ast.walk(tree) if isinstance(call, ast.Call)
            and getattr(call.func, "id", None) == "DeclareLaunchArgument"}


def test_launch_file_declares_its_arguments_and_is_installed():
    assert _declared_arguments() == ARGUMENTS
    assert 'f"share/{PACKAGE}/launch", glob("launch/*.launch.py")' in (REPO / "setup.py").read_text()
    depends = {e.text for e in ET.parse(REPO / "package.xml").getroot().iter("exec_depend")}
    assert {"launch", "launch_ros", "lifecycle_msgs"} <= depends


@pytest.mark.skipif(importlib.util.find_spec("launch_ros") is None,
                    reason="launch_ros is not installed (not on PyPI; comes with a ROS 2 install)")
def test_lifecycle_launch_with_autostart_reaches_active():
    from launch import LaunchDescription, LaunchService
    from launch.actions import IncludeLaunchDescription
    from launch.launch_description_sources import PythonLaunchDescriptionSource
    from lifecycle_msgs.msg import State
    from lifecycle_msgs.srv import GetState

    include = IncludeLaunchDescription(PythonLaunchDescriptionSource(str(LAUNCH_FILE)), launch_arguments={
        "namespace": "launched", "lifecycle": "true", "checkpoint": "tiny"}.items())
    service = LaunchService()
    service.include_launch_description(LaunchDescription([include]))
    runner = threading.Thread(target=service.run, daemon=True)
    runner.start()
    try:
        with RosClient("launch_test") as client:
            def active() -> bool:
                try:
                    response = client.call(GetState, "/launched/mambatrack/get_state", GetState.Request(), timeout=5)
                except AssertionError:
                    return False
                return response.current_state.id == State.PRIMARY_STATE_ACTIVE
            wait_until(active, 120, interval=0.5, what="the launched node active")
    finally:
        service.shutdown()
        runner.join(30)
        time.sleep(0.5)
