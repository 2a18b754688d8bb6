# Copyright 2025 hapfi_ros developers. MIT License.
"""The ``hapfi_planner`` lifecycle node: camera + detections + instruction + executed reports -> next sub-goal.

Wiring only: :class:`~hapfi_ros.planning_session.PlanningSession` holds the protocol (which frame answers
which step, HAPFI, the reply, the counters). The lifecycle (``ros2 lifecycle set /hapfi_planner ...``):

- unconfigured: parameters only, up in about a second (torch is imported by ``configure``);
- ``configure``: imports the model code, loads and checks the checkpoint, builds the session; a bad
  checkpoint fails the transition, with the reason in the log;
- ``activate`` opens the subscriptions, publishers and timers; ``deactivate`` closes them (planning
  stops, the model stays loaded); ``cleanup`` frees the model.

With ``autostart`` (the default) the node configures and activates itself. Everything runs on the
single-threaded executor: a callback parses its message and hands it to the session, which plans a step
it completes at once. No second Python thread competes for the GIL (a worker thread did, and under a
flood of frames the two starved each other). While a step is planned, DDS keeps the newest camera
frames (depth 2) and every executed report (keep all); nothing queues in Python.

    ros2 run hapfi_ros planner --ros-args --params-file config/planner.yaml -p checkpoint:=models/hapfi-full
"""

from __future__ import annotations

import gc
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import String

from hapfi_ros.nodes.qos import EVERY_MESSAGE, LATCHED, RELIABLE, camera_subscription, instruction_subscription
from hapfi_ros.planning_session import TRIGGERS, PlanningSession
from hapfi_ros.ros_io import (
    parse_detections,
    parse_episode,
    parse_executed,
    parse_instruction,
    rgb_from_image_msg,
    stamp_to_ns,
)
from hapfi_ros.subgoal import InvalidInput
from hapfi_ros.topics import CAMERA, DETECTIONS, DIAGNOSTICS, EPISODE, EXECUTED, INSTRUCTION, SUBGOAL

RCLError = rclpy_implementation.RCLError
NODE_NAME = "hapfi_planner"
RELIABILITIES = {"best_effort": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}
DURABILITIES = {"transient_local": DurabilityPolicy.TRANSIENT_LOCAL, "volatile": DurabilityPolicy.VOLATILE}
#: (name, default, description); defaults match config/planner.yaml.
PARAMETERS: tuple[tuple[str, Any, str], ...] = (
    ("autostart", True, "configure and activate at start-up; false: wait for ros2 lifecycle set"),
    ("checkpoint", "", "HAPFI checkpoint folder; empty = the shipped models/hapfi-full"),
    ("device", "cpu", "torch device: cpu, cuda, cuda:0, ..."),
    ("history_length", 0, "l, the number of past steps averaged; 0 = the checkpoint's own"),
    ("trigger", "executed", "executed: plan after each hapfi/executed report; frame: on every new frame"),
    ("sync_slop_s", 0.02, "image and detections pair when their stamps differ by at most this (s)"),
    ("frame_timeout_s", 2.0, "wait this long for a suitable frame, then plan from the newest (stale_frame)"),
    ("score_threshold", 0.0, "detections scored below this are ignored (0: every box, as in training)"),
    ("image_reliability", "best_effort", "camera QoS reliability: best_effort or reliable"),
    ("instruction_durability", "transient_local",
     "instruction QoS durability: transient_local or volatile (volatile hears plain publishers)"),
)
POLL_PERIOD_S = 0.05
DIAGNOSTICS_PERIOD_S = 1.0


class StartupError(Exception):
    """The planner cannot be configured (bad parameter, missing checkpoint); the message says what to do."""


def _choice(name: str, value: str, choices) -> str:
    if value not in choices:
        raise StartupError(f"parameter {name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def load_planner(checkpoint: str, device: str, history_length: int, score_threshold: float):
    """(streaming planner, model config, folder) of a checkpoint folder ('' = the shipped default)."""
    from hapfi_ros.history import StreamingPlanner
    from hapfi_ros.model.checkpoint import CheckpointError, load_checkpoint
    from hapfi_ros.paths import DEFAULT_MODEL, find_shipped_model

    try:
        folder = Path(checkpoint) if checkpoint else find_shipped_model(DEFAULT_MODEL)
        model, tokenizer, _ = load_checkpoint(folder, device)
        planner = StreamingPlanner(model, tokenizer, history_length=history_length or None, device=device,
                                   score_threshold=score_threshold)
    except (CheckpointError, InvalidInput, FileNotFoundError, NotADirectoryError, RuntimeError) as error:
        raise StartupError(f"cannot load the checkpoint: {error}; pass one with "
                           "--ros-args -p checkpoint:=<folder>") from None
    return planner, model.config, folder


class PlannerNode(LifecycleNode):
    """Subscribes to the robot's inputs while active, publishes ``hapfi/subgoal`` and ``/diagnostics``."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.session: PlanningSession | None = None
        #: What activate opened, with the method that closes each: deactivate closes them.
        self._opened: list[tuple[Callable[[Any], Any], Any]] = []
        try:
            for name, default, description in PARAMETERS:
                self.declare_parameter(name, default, ParameterDescriptor(description=description))
        except ParameterException as error:
            raise StartupError(f"{error}; see config/planner.yaml for each parameter's type") from None

    def _value(self, name: str) -> Any:
        return self.get_parameter(name).value

    def start(self) -> bool:
        """``autostart``: configure, then activate; False when a transition failed (the log says why)."""
        return (self.trigger_configure() == TransitionCallbackReturn.SUCCESS
                and self.trigger_activate() == TransitionCallbackReturn.SUCCESS)

    # -- lifecycle -----------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            trigger = _choice("trigger", self._value("trigger"), TRIGGERS)
            planner, config, folder = load_planner(self._value("checkpoint"), self._value("device"),
                                                   self._value("history_length"), self._value("score_threshold"))
            self.session = PlanningSession(
                planner, uses_vision=config.uses_vision, uses_boxes=config.uses_boxes, trigger=trigger,
                sync_slop_s=self._value("sync_slop_s"), frame_timeout_s=self._value("frame_timeout_s"),
                logger=self.get_logger(), resolve=self.resolve_topic_name)
        except Exception as error:  # noqa: BLE001 - rclpy would swallow it: the log must say why
            self.get_logger().error(f"configure failed: {error}")
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info(f"configured: {folder} ({config.row} row, l={planner.history_length}) on "
                               f"{self._value('device')}, trigger {trigger}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            image_reliability = RELIABILITIES[_choice("image_reliability", self._value("image_reliability"),
                                                      RELIABILITIES)]
            instruction_durability = DURABILITIES[
                _choice("instruction_durability", self._value("instruction_durability"), DURABILITIES)]
        except StartupError as error:
            self.get_logger().error(f"activate failed: {error}")
            return TransitionCallbackReturn.FAILURE
        self.subgoal_pub = self.create_publisher(String, SUBGOAL, EVERY_MESSAGE,
                                                 event_callbacks=self._publisher_events(SUBGOAL))
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, RELIABLE)
        self._opened += [(self.destroy_publisher, self.subgoal_pub), (self.destroy_publisher, self.diagnostics_pub)]
        self._subscribe(Image, CAMERA, camera_subscription(image_reliability), self.on_image, "image_reliability")
        self._subscribe(String, DETECTIONS, RELIABLE, self.on_detections)
        self._subscribe(String, INSTRUCTION, instruction_subscription(instruction_durability), self.on_instruction,
                        "instruction_durability")
        self._subscribe(String, EXECUTED, EVERY_MESSAGE, self.on_executed)
        self._subscribe(String, EPISODE, LATCHED, self.on_episode)
        for period_s, callback in ((POLL_PERIOD_S, self.on_poll), (DIAGNOSTICS_PERIOD_S, self.publish_diagnostics)):
            self._opened.append((self.destroy_timer, self.create_timer(period_s, callback)))
        self.get_logger().info(f"active: waiting for an instruction on {self.resolve_topic_name(INSTRUCTION)}")
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._close()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.session = None
        gc.collect()  # the model's tensors go now, not at some later collection
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._close()
        return self.on_cleanup(state)

    def _LifecycleNodeMixin__change_state(self, transition_id: int) -> TransitionCallbackReturn:
        """A transition the current state does not have fails (rclcpp's answer); rclpy (Jazzy) raises
        RCLError out of the change_state service instead, which ends the node."""
        try:
            return super()._LifecycleNodeMixin__change_state(transition_id)
        except RCLError as error:
            self.get_logger().warning(f"lifecycle transition {transition_id} refused: {error}")
            return TransitionCallbackReturn.FAILURE

    def _close(self) -> None:
        for close, entity in self._opened:
            close(entity)
        self._opened.clear()

    # -- subscriptions: parse, hand to the session, publish what it answers ----------------------------
    def _subscribe(self, msg_type, topic: str, qos, callback, parameter: str | None = None) -> None:
        """A subscription that logs an incompatible QoS (naming the parameter that fixes it)."""
        hint = f" (set the {parameter} parameter to match the publisher)" if parameter else ""

        def incompatible(info) -> None:
            self.get_logger().error(
                f"incompatible QoS on {self.resolve_topic_name(topic)}: a publisher offers a QoS this "
                f"subscription cannot use (policy id {info.last_policy_kind}, {info.total_count} so far); "
                f"no messages will arrive{hint}")

        subscription = self.create_subscription(
            msg_type, topic, callback, qos, event_callbacks=SubscriptionEventCallbacks(incompatible_qos=incompatible))
        self._opened.append((self.destroy_subscription, subscription))

    def _publisher_events(self, topic: str) -> PublisherEventCallbacks:
        def incompatible(info) -> None:
            self.get_logger().error(
                f"incompatible QoS on {self.resolve_topic_name(topic)}: a subscriber requests a QoS this "
                f"reliable publisher does not offer (policy id {info.last_policy_kind}); it hears nothing")

        return PublisherEventCallbacks(incompatible_qos=incompatible)

    def _parsed(self, topic: str, parse: Callable[[Any], Any], data: Any) -> Any | None:
        """``parse(data)``, or None when the message is bad (the session counts it and warns)."""
        try:
            return parse(data)
        except InvalidInput as error:
            self.session.reject(topic, error, time.monotonic_ns())
            return None

    def on_image(self, msg: Image) -> None:
        now_ns = time.monotonic_ns()
        if (rgb := self._parsed(CAMERA, rgb_from_image_msg, msg)) is not None:
            stamp_ns = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
            self._publish(self.session.on_image(stamp_ns, rgb, now_ns))

    def on_detections(self, msg: String) -> None:
        now_ns = time.monotonic_ns()
        if (detections := self._parsed(DETECTIONS, parse_detections, msg.data)) is not None:
            self._publish(self.session.on_detections(detections, now_ns))

    def on_instruction(self, msg: String) -> None:
        now_ns = time.monotonic_ns()
        if (instruction := self._parsed(INSTRUCTION, parse_instruction, msg.data)) is not None:
            self._publish(self.session.on_instruction(instruction, now_ns))

    def on_executed(self, msg: String) -> None:
        now_ns = time.monotonic_ns()
        if (report := self._parsed(EXECUTED, parse_executed, msg.data)) is not None:
            self._publish(self.session.on_executed(report, now_ns))

    def on_episode(self, msg: String) -> None:
        if (episode := self._parsed(EPISODE, parse_episode, msg.data)) is not None:
            self.session.on_episode(episode)

    def on_poll(self) -> None:
        self._publish(self.session.poll(time.monotonic_ns()))

    def _publish(self, replies: list[dict[str, Any]]) -> None:
        for reply in replies:
            self.subgoal_pub.publish(String(data=json.dumps(reply)))

    def publish_diagnostics(self) -> None:
        values = self.session.diagnostics()
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if self.session.degraded else DiagnosticStatus.OK,
            name=f"{self.get_fully_qualified_name()}: planning", hardware_id="hapfi",
            message=f"{values['steps_planned']} steps planned",
            values=[KeyValue(key=key, value=str(value)) for key, value in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_pub.publish(array)


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = PlannerNode()
        if node.get_parameter("autostart").value and not node.start():
            return 2
        rclpy.spin(node)
    except StartupError as error:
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
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
