# Copyright 2025 hapfi_ros developers. MIT License.
"""The ``hapfi_planner`` lifecycle node: camera + detections + instruction + executed reports -> next sub-goal.

Wiring only: :class:`~hapfi_ros.planning_session.PlanningSession` holds the protocol, and
:mod:`~hapfi_ros.nodes.planner_config` the parameters. Unconfigured, the node starts without torch;
``configure`` imports the model code and loads the checkpoint (a bad one fails the transition, the log says
why), ``activate`` opens the subscriptions, publishers and timers, ``deactivate`` closes them, ``cleanup``
frees the model; ``autostart`` (default) configures and activates. Every callback runs on the one executor
thread and plans the step it completes at once (a worker thread starved the callbacks of the GIL under a
flood of frames); meanwhile DDS keeps the newest camera frames and every executed report. After each
step's sub-goal, ``hapfi/debug_image`` (:mod:`~hapfi_ros.debug_image`) is drawn and published, only while
someone subscribes to it.

    ros2 run hapfi_ros planner --ros-args \\
        --params-file $(ros2 pkg prefix --share hapfi_ros)/config/planner.yaml -p checkpoint:=hapfi-full
"""

from __future__ import annotations

import gc
import json
import signal
import sys
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.signals import uninstall_signal_handlers
from sensor_msgs.msg import Image
from std_msgs.msg import String

from hapfi_ros import ros_io
from hapfi_ros.debug_image import draw_debug_image
from hapfi_ros.errors import InvalidInput
from hapfi_ros.nodes import planner_config, qos
from hapfi_ros.nodes.messages import diagnostic_array, image_message
from hapfi_ros.planning_session import RUNTIME_SETTINGS, PlanningSession
from hapfi_ros.topics import (
    CAMERA,
    DEBUG_IMAGE,
    DETECTIONS,
    DIAGNOSTICS,
    EPISODE,
    EXECUTED,
    INSTRUCTION,
    SUBGOAL,
)

RCLError = rclpy_implementation.RCLError
NODE_NAME = "hapfi_planner"
POLL_PERIOD_S = 0.05
DIAGNOSTICS_PERIOD_S = 1.0


class PlannerNode(LifecycleNode):
    """Subscribes to the robot's inputs while active, publishes ``hapfi/subgoal``, ``hapfi/debug_image`` and
    ``/diagnostics``."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.session: PlanningSession | None = None
        #: The camera's frame_id, for the debug image's header.
        self.camera_frame_id = ""
        #: What activate opened, with the method that closes each: deactivate closes them.
        self._opened: list[tuple[Callable[[Any], Any], Any]] = []
        # Before the declarations, so that the values given at start-up are checked as later ones are.
        self.add_on_set_parameters_callback(
            lambda parameters: planner_config.check(parameters, self.session is not None, bool(self._opened)))
        self.add_post_set_parameters_callback(self._apply_parameters)
        try:
            self.declare_parameters("", [(item.name, item.default, item.descriptor())
                                         for item in planner_config.PARAMETERS])
        except ParameterException as error:
            raise planner_config.StartupError(f"{error}; see config/planner.yaml for each parameter") from None
        if self._value("autostart") and not (self.trigger_configure() == TransitionCallbackReturn.SUCCESS
                                             and self.trigger_activate() == TransitionCallbackReturn.SUCCESS):
            raise planner_config.StartupError("autostart: configure or activate failed (the log above says why)")

    def _value(self, name: str) -> Any:  # None for one not set (label_map)
        return self.get_parameter_or(name, Parameter(name)).value

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        for parameter in parameters:
            if self.session is not None and parameter.name in RUNTIME_SETTINGS:
                self.session.update(parameter.name, parameter.value)

    # -- lifecycle -----------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.session, summary = planner_config.build_session(self._value, self.get_logger(),
                                                                 self.resolve_topic_name)
        except Exception as error:  # noqa: BLE001 - rclpy would swallow it: the log must say why
            self.get_logger().error(f"configure failed: {error}")
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info(f"configured: {summary}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        events = qos.publisher_events(self.get_logger(), self.resolve_topic_name(SUBGOAL))
        self.subgoal_pub = self.create_publisher(String, SUBGOAL, qos.EVERY_MESSAGE, event_callbacks=events)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, qos.RELIABLE)
        self.debug_image_pub = self.create_publisher(Image, DEBUG_IMAGE, qos.CAMERA_PUBLISHER)
        self._opened += [(self.destroy_publisher, publisher)
                         for publisher in (self.subgoal_pub, self.diagnostics_pub, self.debug_image_pub)]
        camera, detections, instruction = planner_config.subscription_qos(self._value)
        detections_type, self._parse_detections = planner_config.detections_input(self._value)
        self._subscribe(Image, CAMERA, camera, self.on_image, "image_reliability")
        self._subscribe(detections_type, DETECTIONS, detections, self.on_detections, "detections_reliability")
        self._subscribe(String, INSTRUCTION, instruction, self.on_instruction, "instruction_durability")
        self._subscribe(String, EXECUTED, qos.EVERY_MESSAGE, self.on_executed)
        self._subscribe(String, EPISODE, qos.LATCHED, self.on_episode)
        for period_s, callback in ((POLL_PERIOD_S, self.on_poll), (DIAGNOSTICS_PERIOD_S, self.publish_diagnostics)):
            self._opened.append((self.destroy_timer, self.create_timer(period_s, callback)))
        self.get_logger().info(f"active: waiting for an instruction on {self.resolve_topic_name(INSTRUCTION)}")
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        for close, entity in self._opened:
            close(entity)
        self._opened.clear()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.session = None
        gc.collect()  # the model's tensors go now, not at some later collection
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.on_deactivate(state)  # closes what is open when shutdown comes from active
        return self.on_cleanup(state)

    def _LifecycleNodeMixin__change_state(self, transition_id: int) -> TransitionCallbackReturn:
        """A transition the current state does not have fails (rclcpp's answer); rclpy (Jazzy) raises
        RCLError out of the change_state service instead, which ends the node."""
        try:
            return super()._LifecycleNodeMixin__change_state(transition_id)
        except RCLError as error:
            self.get_logger().warning(f"lifecycle transition {transition_id} refused: {error}")
            return TransitionCallbackReturn.FAILURE

    # -- subscriptions: parse, hand to the session, publish what it answers ----------------------------
    def _subscribe(self, msg_type, topic: str, profile, callback, parameter: str | None = None) -> None:
        events = qos.subscription_events(self.get_logger(), self.resolve_topic_name(topic), parameter)
        self._opened.append((self.destroy_subscription,
                             self.create_subscription(msg_type, topic, callback, profile, event_callbacks=events)))

    def _feed(self, topic: str, parse: Callable[[Any], Any], data: Any, feed: Callable[..., Any]) -> None:
        """``feed(parse(data), now_ns)`` (a session method) and publish what it answers, if anything; a message
        that does not parse is the session's to count (and warn about)."""
        try:
            value = parse(data)
        except InvalidInput as error:
            self.session.reject(topic, error, time.monotonic_ns())
            return
        self._publish(feed(value, time.monotonic_ns()) or [])

    def on_image(self, msg: Image) -> None:
        stamp_ns = ros_io.stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
        self.camera_frame_id = msg.header.frame_id
        self._feed(CAMERA, ros_io.rgb_from_image_msg, msg, partial(self.session.on_image, stamp_ns))

    def on_detections(self, msg: Any) -> None:
        self._feed(DETECTIONS, self._parse_detections, msg, self.session.on_detections)

    def on_instruction(self, msg: String) -> None:
        self._feed(INSTRUCTION, ros_io.parse_instruction, msg.data, self.session.on_instruction)

    def on_executed(self, msg: String) -> None:
        self._feed(EXECUTED, ros_io.parse_executed, msg.data, self.session.on_executed)

    def on_episode(self, msg: String) -> None:
        self._feed(EPISODE, ros_io.parse_episode, msg.data, lambda episode, _: self.session.on_episode(episode))

    def on_poll(self) -> None:
        self._publish(self.session.poll(time.monotonic_ns()))

    def _publish(self, replies: list[dict[str, Any]]) -> None:
        for reply in replies:
            self.subgoal_pub.publish(String(data=json.dumps(reply)))
        if replies and self.debug_image_pub.get_subscription_count() > 0:
            self.publish_debug_image()

    def publish_debug_image(self) -> None:
        """The last step's frame, boxes, sub-goal and the last refusal, stamped as that frame."""
        planned = self.session.last_planned
        if planned is None or planned.frame is None:  # a row without vision plans from no frame
            return
        rgb = draw_debug_image(planned.frame.rgb, planned.frame.detections, planned.reply,
                               self.session.last_failure, self.session.planner.score_threshold)
        self.debug_image_pub.publish(image_message(rgb, planned.frame.stamp_ns, frame_id=self.camera_frame_id))

    def publish_diagnostics(self) -> None:
        degraded, message = self.session.health(time.monotonic_ns())
        self.diagnostics_pub.publish(diagnostic_array(
            f"{self.get_fully_qualified_name()}: planning", message, self.session.diagnostics(), degraded,
            self.get_clock().now().to_msg()))


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = PlannerNode()
        rclpy.spin(node)
    except planner_config.StartupError as error:
        print(f"{NODE_NAME}: error: {error}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        # A SIGTERM that shuts the context down while the executor builds its wait set surfaces as
        # RCLError ("the given context is not valid") instead of ExternalShutdownException.
        if rclpy.ok():
            raise
    finally:
        # rclpy's signal thread may still be triggering the executor's guard condition, which shutdown destroys:
        # joined first (a crash with SIGSEGV on Ctrl-C, rarely, otherwise). Further Ctrl-Cs are ignored from here:
        # ros2 launch forwards a SIGINT the terminal already sent the whole group, and Python's own handler, back
        # after the uninstall, would raise KeyboardInterrupt into the clean-up or the interpreter's exit (a
        # traceback, seen once in CI). SIGTERM and SIGKILL still end the process.
        uninstall_signal_handlers()
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
