"""The planner closed loop with the simulated ALFRED world: ``ros2 launch hapfi_ros closed_loop.launch.py``.

Starts the planner of planner.launch.py (same arguments: namespace, the topic remaps, params_file,
checkpoint, managed, detections_format) and ``alfred_sim`` beside it, in the same namespace and with the
same remaps, on ``episode`` (default: the bundled bags; a bag, a folder of bags or a shipped name such as
``bags/<episode>``) with failures injected at ``failure_rate`` (default 0.5) and ``seed``, recording to
``record`` when given. The launch ends when alfred_sim is done, with 0 when it finished and 1 when it failed;
a planner that fails to start shuts alfred_sim down and ends the launch with 1.
"""

from pathlib import Path

from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription
from launch.launch_description import LaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import PathJoinSubstitution
from launch_ros.substitutions import FindPackageShare

from hapfi_ros.launching import driver


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument("episode", default_value=PathJoinSubstitution([FindPackageShare("hapfi_ros"), "bags"]),
                              description="episode bag(s) to run closed loop (default: the bundled bags)"),
        DeclareLaunchArgument("failure_rate", default_value="0.5",
                              description="share of the episodes with injected failures"),
        DeclareLaunchArgument("seed", default_value="0", description="world, frame and failure seed"),
        DeclareLaunchArgument("record", default_value="", description="plan bag folder to write (empty: none)"),
        DeclareLaunchArgument("timeout", default_value="60",
                              description="seconds to wait for the planner (it loads its model) and each answer"),
        DeclareLaunchArgument("detections_format", default_value="json",
                              description="json or vision_msgs: the detections alfred_sim sends, the planner reads"),
        IncludeLaunchDescription(PythonLaunchDescriptionSource(str(Path(__file__).with_name("planner.launch.py")))),
        driver("alfred_sim", ("episode", "failure_rate", "seed", "detections_format", "timeout")),
    ])
