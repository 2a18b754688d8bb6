"""Replay ALFRED episode bags through the planner: ``ros2 launch hapfi_ros replay.launch.py episode:=<bag>``.

Starts the planner of planner.launch.py (same arguments: namespace, the topic remaps, params_file,
checkpoint, managed, detections_format) and ``alfred_player`` beside it, in the same namespace and with the
same remaps, on ``episode`` (default: the bundled bags; a bag, a folder of bags or a shipped name such as
``bags/<episode>``), recording to ``record`` when given. The launch ends when the player is done, with 0 when
it finished and 1 when it failed; a planner that fails to start shuts the player down and ends the launch
with 1. ``detections_format:=vision_msgs`` sends and reads the detections as ``vision_msgs/Detection2DArray``.
"""

from pathlib import Path

from launch.actions import IncludeLaunchDescription
from launch.launch_description import LaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource

from hapfi_ros.launching import driver, driver_arguments


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        *driver_arguments("alfred_player", "replay"),
        IncludeLaunchDescription(PythonLaunchDescriptionSource(str(Path(__file__).with_name("planner.launch.py")))),
        driver("alfred_player"),
    ])
