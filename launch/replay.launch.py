"""Replay ALFRED episode bags through the planner: ``ros2 launch hapfi_ros replay.launch.py episode:=<bag>``.

Starts ``hapfi_planner`` with config/planner.yaml and ``alfred_player`` on ``episode`` (a bag, a folder
of bags or a bag name under the installed bags/), recording to ``record`` when given, and shuts down
when the player is done. ``managed:=true`` starts the planner unconfigured (``autostart: false``) and
has launch drive its lifecycle, configure and then activate, as a lifecycle manager would; by default
the planner configures and activates itself. ``detections_format:=vision_msgs`` sends and reads the
detections as ``vision_msgs/Detection2DArray``.
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition, UnlessCondition
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown, matches_action
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import LifecycleNode, Node
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition

from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    share = Path(get_package_share_directory("hapfi_ros"))
    episode, record = LaunchConfiguration("episode"), LaunchConfiguration("record")
    managed, detections_format = LaunchConfiguration("managed"), LaunchConfiguration("detections_format")
    parameters = [str(share / "config" / "planner.yaml"), {"checkpoint": LaunchConfiguration("checkpoint"),
                                                           "detections_format": detections_format}]
    planner = Node(package="hapfi_ros", executable="planner", name="hapfi_planner", output="screen",
                   parameters=parameters, condition=UnlessCondition(managed))
    managed_planner = LifecycleNode(package="hapfi_ros", executable="planner", name="hapfi_planner", namespace="",
                                    output="screen", parameters=[*parameters, {"autostart": False}],
                                    condition=IfCondition(managed))

    def transition(transition_id: int) -> EmitEvent:
        return EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(managed_planner),
                                           transition_id=transition_id), condition=IfCondition(managed))

    activate_when_configured = RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=managed_planner, goal_state="inactive",
        entities=[transition(Transition.TRANSITION_ACTIVATE)]), condition=IfCondition(managed))
    has_record = PythonExpression(["'", record, "' != ''"])
    players = [
        Node(package="hapfi_ros", executable="alfred_player", output="screen", condition=IfCondition(has_record),
             arguments=["--episode", episode, "--detections-format", detections_format, "--record", record]),
        Node(package="hapfi_ros", executable="alfred_player", output="screen", condition=UnlessCondition(has_record),
             arguments=["--episode", episode, "--detections-format", detections_format]),
    ]
    stop_when_done = [RegisterEventHandler(OnProcessExit(target_action=player, on_exit=[EmitEvent(event=Shutdown())]))
                      for player in players]
    return LaunchDescription([
        DeclareLaunchArgument("episode", default_value=str(share / "bags"), description="episode bag(s) to replay"),
        DeclareLaunchArgument("record", default_value="", description="plan bag folder to write (empty: none)"),
        DeclareLaunchArgument("checkpoint", default_value="", description="model folder (empty: shipped model)"),
        DeclareLaunchArgument("managed", default_value="false",
                              description="true: launch drives the planner's lifecycle (configure, activate)"),
        DeclareLaunchArgument("detections_format", default_value="json",
                              description="json or vision_msgs: the detections the player sends, the planner reads"),
        planner, managed_planner, activate_when_configured, transition(Transition.TRANSITION_CONFIGURE),
        *players, *stop_when_done,
    ])
