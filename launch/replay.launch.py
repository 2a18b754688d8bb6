"""Replay ALFRED episode bags through the planner: ``ros2 launch hapfi_ros replay.launch.py episode:=<bag>``.

Starts ``hapfi_planner`` with config/planner.yaml and ``alfred_player`` on ``episode`` (a bag, a folder
of bags or a bag name under the installed bags/), recording to ``record`` when given. Kept minimal
on purpose: ``launch`` is not installable on the pip-only machines this package is tested on, so this
file is not exercised by the test suite; ``hapfi demo`` does the same thing without launch.
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition, UnlessCondition
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node

from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    share = Path(get_package_share_directory("hapfi_ros"))
    episode, record = LaunchConfiguration("episode"), LaunchConfiguration("record")
    parameters = [str(share / "config" / "planner.yaml"), {"checkpoint": LaunchConfiguration("checkpoint")}]
    planner = Node(package="hapfi_ros", executable="planner", name="hapfi_planner", output="screen",
                   parameters=parameters)
    has_record = PythonExpression(["'", record, "' != ''"])
    players = [
        Node(package="hapfi_ros", executable="alfred_player", output="screen", condition=IfCondition(has_record),
             arguments=["--episode", episode, "--record", record]),
        Node(package="hapfi_ros", executable="alfred_player", output="screen", condition=UnlessCondition(has_record),
             arguments=["--episode", episode]),
    ]
    stop_when_done = [RegisterEventHandler(OnProcessExit(target_action=player, on_exit=[EmitEvent(event=Shutdown())]))
                      for player in players]
    return LaunchDescription([
        DeclareLaunchArgument("episode", default_value=str(share / "bags"), description="episode bag(s) to replay"),
        DeclareLaunchArgument("record", default_value="", description="plan bag folder to write (empty: none)"),
        DeclareLaunchArgument("checkpoint", default_value="", description="model folder (empty: shipped model)"),
        planner, *players, *stop_when_done,
    ])
