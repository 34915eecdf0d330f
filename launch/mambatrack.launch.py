"""Bring up the MambaTrack tracker: ``ros2 launch mambatrack_ros mambatrack.launch.py [name:=value ...]``.

Arguments:
  namespace     namespace of the node (default: none)
  image_topic   camera topic remapped to the node's ``image`` (default: /camera/image)
  params_file   parameter YAML (default: the installed params/mambatrack.yaml)
  use_sim_time  true: run on /clock (bag playback)
  checkpoint    preset name or .pt file; empty keeps the params file's
  lifecycle     true: the managed node ``mambatrack_lifecycle_node`` (unconfigured until told)
  autostart     with lifecycle: configure, then activate, as soon as it is up (default: true)
"""
from __future__ import annotations

from pathlib import Path

from launch import LaunchContext, LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.events import matches_action
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition

PACKAGE = "mambatrack_ros"


def default_params_file() -> str:
    """The installed parameter file, else the source tree's (a launch file run from a checkout)."""
    try:
        from ament_index_python.packages import get_package_share_directory

        installed = Path(get_package_share_directory(PACKAGE)) / "params" / "mambatrack.yaml"
        if installed.is_file():
            return str(installed)
    except (LookupError, OSError):
        pass
    return str(Path(__file__).resolve().parents[1] / "params" / "mambatrack.yaml")


def _true(context: LaunchContext, name: str) -> bool:
    return LaunchConfiguration(name).perform(context).strip().lower() in ("true", "1", "yes")


def _nodes(context: LaunchContext) -> list:
    parameters: list = [LaunchConfiguration("params_file").perform(context),
                        {"use_sim_time": _true(context, "use_sim_time")}]
    checkpoint = LaunchConfiguration("checkpoint").perform(context)
    if checkpoint:
        parameters.append({"checkpoint": checkpoint})
    image = LaunchConfiguration("image_topic").perform(context)
    common = dict(package=PACKAGE, name="mambatrack", namespace=LaunchConfiguration("namespace").perform(context),
                  parameters=parameters, remappings=[("image", image), ("image/compressed", f"{image}/compressed")],
                  output="screen")
    if not _true(context, "lifecycle"):
        return [Node(executable="mambatrack_node", **common)]
    node = LifecycleNode(executable="mambatrack_lifecycle_node", **common)
    if not _true(context, "autostart"):
        return [node]

    def transition(transition_id: int) -> EmitEvent:
        return EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(node), transition_id=transition_id))

    # Only after configuring: a later deactivate (a manager's choice) must not be undone.
    activate_once_configured = RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=node, start_state="configuring", goal_state="inactive",
        entities=[transition(Transition.TRANSITION_ACTIVATE)]))
    return [node, activate_once_configured, transition(Transition.TRANSITION_CONFIGURE)]


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the node"),
        DeclareLaunchArgument("image_topic", default_value="/camera/image", description="camera Image topic"),
        DeclareLaunchArgument("params_file", default_value=default_params_file(), description="parameter YAML"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="run on /clock"),
        DeclareLaunchArgument("checkpoint", default_value="", description="preset or .pt; empty: the params file's"),
        DeclareLaunchArgument("lifecycle", default_value="false", description="run the managed (lifecycle) node"),
        DeclareLaunchArgument("autostart", default_value="true", description="lifecycle: configure and activate"),
        OpaqueFunction(function=_nodes),
    ])
