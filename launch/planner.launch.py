"""The planner alone: ``ros2 launch hapfi_ros planner.launch.py [namespace:=robot1] [checkpoint:=hapfi-lang]``.

Starts ``hapfi_planner`` in ``namespace`` with ``params_file`` (default: the package's
config/planner.yaml, found by package share), its camera, detections and instruction topics remapped to
``camera_topic``, ``detections_topic`` and ``instruction_topic`` (relative names resolve in the namespace).
``checkpoint`` (a folder or a shipped name such as hapfi-full) and ``detections_format`` override the
params file where given. ``managed:=true`` starts the planner unconfigured (``autostart: false``) and has
launch drive its lifecycle, configure then activate, as a lifecycle manager would; by default it configures
and activates itself. If the planner fails to start (it exits with an error, or a transition fails), the
launch shuts down and ``ros2 launch`` exits with 1. closed_loop.launch.py and replay.launch.py include this
file and take the same arguments.
"""

from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.conditions import evaluate_condition_expression
from launch.events import matches_action
from launch.launch_context import LaunchContext
from launch.launch_description import LaunchDescription
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import LifecycleNode
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from launch_ros.substitutions import FindPackageShare
from lifecycle_msgs.msg import Transition

from hapfi_ros.launching import REMAPPED_TOPICS, end_with, fail, remappings


def planner_actions(context: LaunchContext) -> list:
    """The planner node, its exit handler and, when managed, the transitions launch drives."""
    managed = evaluate_condition_expression(context, [LaunchConfiguration("managed")])
    overrides = {name: LaunchConfiguration(name).perform(context) for name in ("checkpoint", "detections_format")}
    overrides = {name: value for name, value in overrides.items() if value}
    if managed:
        overrides["autostart"] = False
    planner = LifecycleNode(package="hapfi_ros", executable="planner", name="hapfi_planner",
                            namespace=LaunchConfiguration("namespace"), output="screen",
                            parameters=[LaunchConfiguration("params_file"), overrides], remappings=remappings())
    actions = [planner, end_with(planner, "hapfi_planner")]
    if not managed:
        return actions

    def change_state(transition: int) -> EmitEvent:
        return EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(planner), transition_id=transition))

    def on_transition(start_state: str, goal_state: str, action) -> RegisterEventHandler:
        return RegisterEventHandler(OnStateTransition(target_lifecycle_node=planner, start_state=start_state,
                                                      goal_state=goal_state, entities=[action]))

    def failed(transition: str):
        return fail(f"hapfi_planner: the {transition} transition failed (its log above says why); "
                    "shutting the launch down")

    return [*actions,
            on_transition("configuring", "inactive", change_state(Transition.TRANSITION_ACTIVATE)),
            on_transition("configuring", "unconfigured", failed("configure")),
            on_transition("activating", "inactive", failed("activate")),
            change_state(Transition.TRANSITION_CONFIGURE)]


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the planner (e.g. robot1)"),
        *(DeclareLaunchArgument(argument, default_value=topic, description=f"the topic the planner reads as {topic}")
          for argument, topic in REMAPPED_TOPICS.items()),
        DeclareLaunchArgument("params_file",
                              default_value=PathJoinSubstitution([FindPackageShare("hapfi_ros"), "config",
                                                                  "planner.yaml"]),
                              description="planner parameters (default: the package's config/planner.yaml)"),
        DeclareLaunchArgument("checkpoint", default_value="",
                              description="checkpoint folder or shipped name (hapfi-full, hapfi-lang, ...); "
                                          "empty: the params file's"),
        DeclareLaunchArgument("detections_format", default_value="",
                              description="json or vision_msgs; empty: the params file's"),
        DeclareLaunchArgument("managed", default_value="false",
                              description="true: launch drives the planner's lifecycle (configure, activate)"),
        OpaqueFunction(function=planner_actions),
    ])
