"""What the package's launch files (``launch/*.launch.py``) share: the topic remaps, the arguments and node of
the process that drives the planner, and how a launch ends.

``ros2 launch`` (launch 3.4) returns 1 only when an exception reaches its event loop: a ``Shutdown`` event,
whatever its reason, ends it with 0 (measured: a process exiting with 2, then ``Shutdown``, gives 0). So a
process that exits with an error, or a planner whose lifecycle transition fails, before the launch is
shutting down raises :class:`LaunchFailed`: launch logs it, shuts every other process down with it as the
reason, and ``ros2 launch`` exits with 1. A process that finishes (exit code 0) shuts the launch down with 0.

Imported by the launch files only (it needs the ``launch`` packages, which the nodes do not).
"""

from __future__ import annotations

from launch.actions import DeclareLaunchArgument, EmitEvent, ExecuteProcess, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.events.process import ProcessExited
from launch.launch_context import LaunchContext
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from hapfi_ros.topics import CAMERA, DETECTIONS, INSTRUCTION

#: Launch argument -> the topic it remaps, for the planner and for the node that talks to it.
REMAPPED_TOPICS = {"camera_topic": CAMERA, "detections_topic": DETECTIONS, "instruction_topic": INSTRUCTION}


class LaunchFailed(RuntimeError):
    """A process of the launch failed; raised into the launch loop so that ``ros2 launch`` returns 1."""


def remappings() -> list[tuple[str, LaunchConfiguration]]:
    """The remaps of :data:`REMAPPED_TOPICS`, from their launch arguments (each defaults to its topic)."""
    return [(topic, LaunchConfiguration(argument)) for argument, topic in REMAPPED_TOPICS.items()]


def fail(reason: str) -> OpaqueFunction:
    """An action that fails the launch with ``reason`` (nothing once the launch is shutting down)."""
    def raise_unless_shutting_down(context: LaunchContext) -> None:
        if not context.is_shutdown:
            raise LaunchFailed(reason)

    return OpaqueFunction(function=raise_unless_shutting_down)


def end_with(process: ExecuteProcess, what: str) -> RegisterEventHandler:
    """When ``process`` exits before the launch is shutting down: shut the launch down (``what`` finished) if
    it exited with 0, else fail it with the exit code."""
    def on_exit(event: ProcessExited, context: LaunchContext) -> list | None:
        if context.is_shutdown:
            return None
        if event.returncode != 0:
            raise LaunchFailed(f"{what} exited with code {event.returncode} (its log above says why); "
                               "shutting the launch down")
        return [EmitEvent(event=Shutdown(reason=f"{what} finished"))]

    return RegisterEventHandler(OnProcessExit(target_action=process, on_exit=on_exit))


#: The launch arguments of ``driver_arguments`` that ``driver`` passes on as ``--<option> <value>`` (``record``
#: is passed only when set).
DRIVER_OPTIONS = ("episode", "detections_format", "timeout")


def driver_arguments(executable: str, runs: str) -> list[DeclareLaunchArgument]:
    """The launch arguments of a launch file whose ``executable`` drives the planner: ``episode`` (what it
    ``runs``; default: the bundled bags), ``record``, ``timeout`` and ``detections_format``."""
    bundled = PathJoinSubstitution([FindPackageShare("hapfi_ros"), "bags"])
    return [
        DeclareLaunchArgument("episode", default_value=bundled,
                              description=f"episode bag(s) to {runs} (default: the bundled bags)"),
        DeclareLaunchArgument("record", default_value="", description="plan bag folder to write (empty: none)"),
        DeclareLaunchArgument("timeout", default_value="60",
                              description="seconds to wait for the planner (it loads its model) and each answer"),
        DeclareLaunchArgument("detections_format", default_value="json",
                              description=f"json or vision_msgs: the detections {executable} sends, the planner "
                                          "reads"),
    ]


def driver(executable: str, options: tuple[str, ...] = ()) -> OpaqueFunction:
    """The node that drives the planner (``alfred_player``, ``alfred_sim``), in the planner's namespace and
    with its remaps, given ``--<option> <value>`` for each launch argument of ``DRIVER_OPTIONS`` and then of
    ``options`` (``--record`` only when ``record`` is set), and the end of the launch when it exits."""
    def actions(context: LaunchContext) -> list:
        def value(name: str) -> str:
            return LaunchConfiguration(name).perform(context)

        arguments = [word for name in (*DRIVER_OPTIONS, *options)
                     for word in (f"--{name.replace('_', '-')}", value(name))]
        if value("record"):
            arguments += ["--record", value("record")]
        node = Node(package="hapfi_ros", executable=executable, namespace=LaunchConfiguration("namespace"),
                    output="screen", arguments=arguments, remappings=remappings())
        return [node, end_with(node, executable)]
    return OpaqueFunction(function=actions)
