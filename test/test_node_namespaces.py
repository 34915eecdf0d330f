"""Two drones' trackers on one machine: the shipped parameter file applies in any namespace, and two nodes of
one name and namespace (their topics and services would merge) are named in a warning by both."""
from __future__ import annotations

from rcl_interfaces.srv import GetParameters
from ros_helpers import REPO, NodeProcess, RosClient, random_checkpoint


def test_the_params_file_applies_in_a_namespace_and_namesakes_are_warned_about(tmp_path):
    params = tmp_path / "uav7.yaml"
    params.write_text((REPO / "params" / "mambatrack.yaml").read_text()
                      .replace("score_threshold: 0.3 ", "score_threshold: 0.45"))
    assert "score_threshold: 0.45" in params.read_text()
    args = ["-m", "mambatrack_ros.node", "--ros-args", "-r", "__ns:=/uav7", "--params-file", str(params),
            "-p", f"checkpoint:={random_checkpoint(tmp_path)}", "-p", "device:=cpu"]
    first, second = NodeProcess(args, tmp_path / "first.log"), NodeProcess(args, tmp_path / "second.log")
    with first, RosClient("namespace_test") as client:
        first.wait_for_log(r"\[uav7\.mambatrack\]: mambatrack ready", timeout=120)
        reply = client.call(GetParameters, "/uav7/mambatrack/get_parameters",
                            GetParameters.Request(names=["score_threshold"]), timeout=30)
        assert reply.values[0].double_value == 0.45, "the file's value, not the default"
        with second:
            for node in (first, second):
                node.wait_for_log(r"another node is named /uav7/mambatrack: the two share their topics", timeout=60)
