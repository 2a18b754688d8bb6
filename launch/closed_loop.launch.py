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

from hapfi_ros.launching import driver, driver_arguments


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        *driver_arguments("alfred_sim", "run closed loop"),
        DeclareLaunchArgument("failure_rate", default_value="0.5",
                              description="share of the episodes with injected failures"),
        DeclareLaunchArgument("seed", default_value="0", description="world, frame and failure seed"),
        IncludeLaunchDescription(PythonLaunchDescriptionSource(str(Path(__file__).with_name("planner.launch.py")))),
        driver("alfred_sim", ("failure_rate", "seed")),
    ])
