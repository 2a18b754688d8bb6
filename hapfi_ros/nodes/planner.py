# Copyright 2025 hapfi_ros developers. MIT License.
"""The ``hapfi_planner`` node: camera + detections + instruction + executed reports -> next sub-goal.

A thin rclpy shell around plain objects: :class:`~hapfi_ros.step_assembler.StepAssembler` decides
which frame answers which step (DESIGN §2), :class:`~hapfi_ros.history.StreamingPlanner` runs HAPFI.
Everything runs on the single-threaded executor: a callback parses and pairs its message and, when
that answers a step, plans it at once. No second Python thread competes for the GIL (a worker thread
did, and under a flood of frames the two starved each other). While a step is planned, DDS keeps the
newest camera frames (depth 2) and every executed report (keep all); nothing queues in Python.

    ros2 run hapfi_ros planner --ros-args --params-file config/planner.yaml -p checkpoint:=models/hapfi-full
"""

from __future__ import annotations

import json
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import String

from hapfi_ros.model.inputs import class_id_of_label
from hapfi_ros.nodes.qos import EVERY_MESSAGE, LATCHED, RELIABLE, camera_subscription, instruction_subscription
from hapfi_ros.ros_io import (
    ns_to_stamp,
    parse_detections,
    parse_episode,
    parse_executed,
    parse_instruction,
    rgb_from_image_msg,
    stamp_to_ns,
)
from hapfi_ros.step_assembler import StepAssembler, StepReady
from hapfi_ros.subgoal import InvalidInput

RCLError = rclpy_implementation.RCLError
NODE_NAME = "hapfi_planner"
TRIGGERS = ("executed", "frame")
RELIABILITIES = {"best_effort": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}
DURABILITIES = {"transient_local": DurabilityPolicy.TRANSIENT_LOCAL, "volatile": DurabilityPolicy.VOLATILE}
#: (name, default, description); defaults match config/planner.yaml.
PARAMETERS: tuple[tuple[str, Any, str], ...] = (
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
WARN_THROTTLE_S = 5.0
LATENCY_WINDOW = 500


class StartupError(Exception):
    """The node cannot start (bad parameter, missing checkpoint); the message says what to do."""


def _choice(name: str, value: str, choices) -> str:
    if value not in choices:
        raise StartupError(f"parameter {name} must be one of {', '.join(choices)}, got {value!r}")
    return value


class PlannerNode(Node):
    """Subscribes to the robot's inputs, publishes ``hapfi/subgoal`` and ``/diagnostics``."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        try:
            for name, default, description in PARAMETERS:
                self.declare_parameter(name, default, ParameterDescriptor(description=description))
        except ParameterException as error:
            raise StartupError(f"{error}; see config/planner.yaml for each parameter's type") from None
        value = {name: self.get_parameter(name).value for name, _, _ in PARAMETERS}
        self.trigger = _choice("trigger", value["trigger"], TRIGGERS)
        image_reliability = RELIABILITIES[_choice("image_reliability", value["image_reliability"], RELIABILITIES)]
        instruction_durability = DURABILITIES[
            _choice("instruction_durability", value["instruction_durability"], DURABILITIES)]
        if value["sync_slop_s"] < 0 or value["frame_timeout_s"] <= 0 or value["history_length"] < 0:
            raise StartupError("sync_slop_s must be >= 0, frame_timeout_s > 0 and history_length >= 0")
        self.planner, config = self._load_planner(value)
        self.assembler = StepAssembler(
            int(value["sync_slop_s"] * 1e9), int(value["frame_timeout_s"] * 1e9),
            # Planning on frames needs frames, also for a row that does not look at them.
            needs_image=config.uses_vision or self.trigger == "frame", needs_detections=config.uses_boxes,
            pick_newest=self.trigger == "frame")
        self.instruction: str | None = None
        self.episode_message: dict[str, Any] = {}
        self.episode_id: str | None = None
        self.steps_planned = 0
        self.inputs_rejected = 0
        self.reports_failed = 0
        self.unknown_labels = 0
        self.latencies_ms: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.last_warning: dict[str, float] = {}

        self.subgoal_pub = self.create_publisher(String, "hapfi/subgoal", EVERY_MESSAGE,
                                                 event_callbacks=self._publisher_events("hapfi/subgoal"))
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", RELIABLE)
        self.create_subscription(Image, "camera/image_raw", self.on_image, camera_subscription(image_reliability),
                                 event_callbacks=self._subscription_events("camera/image_raw", "image_reliability"))
        self.create_subscription(String, "detections", self.on_detections, RELIABLE,
                                 event_callbacks=self._subscription_events("detections"))
        self.create_subscription(String, "instruction", self.on_instruction,
                                 instruction_subscription(instruction_durability),
                                 event_callbacks=self._subscription_events("instruction", "instruction_durability"))
        self.create_subscription(String, "hapfi/executed", self.on_executed, EVERY_MESSAGE,
                                 event_callbacks=self._subscription_events("hapfi/executed"))
        self.create_subscription(String, "alfred/episode", self.on_episode, LATCHED,
                                 event_callbacks=self._subscription_events("alfred/episode"))
        self.create_timer(POLL_PERIOD_S, self.on_poll)
        self.create_timer(DIAGNOSTICS_PERIOD_S, self.publish_diagnostics)
        self.get_logger().info(
            f"planning with {self.checkpoint} ({config.row} row, l={self.planner_history_length}) on "
            f"{value['device']}, trigger {self.trigger}; waiting for an instruction on "
            f"{self.resolve_topic_name('instruction')}")

    def _load_planner(self, value: dict[str, Any]):
        from hapfi_ros.history import StreamingPlanner
        from hapfi_ros.model.checkpoint import CheckpointError, load_checkpoint
        from hapfi_ros.paths import DEFAULT_MODEL, find_shipped_model

        try:
            folder = Path(value["checkpoint"]) if value["checkpoint"] else find_shipped_model(DEFAULT_MODEL)
            model, tokenizer, _ = load_checkpoint(folder, value["device"])
            planner = StreamingPlanner(model, tokenizer, history_length=value["history_length"] or None,
                                       device=value["device"], score_threshold=value["score_threshold"])
        except (CheckpointError, InvalidInput, FileNotFoundError, NotADirectoryError, RuntimeError) as error:
            raise StartupError(f"cannot load the checkpoint: {error}; pass one with "
                               f"--ros-args -p checkpoint:=<folder>") from None
        self.checkpoint = folder
        self.planner_history_length = value["history_length"] or model.config.history_length
        return planner, model.config

    # -- QoS events ---------------------------------------------------------------------------------
    def _subscription_events(self, topic: str, parameter: str | None = None) -> SubscriptionEventCallbacks:
        hint = f" (set the {parameter} parameter to match the publisher)" if parameter else ""

        def incompatible(info) -> None:
            self.get_logger().error(
                f"incompatible QoS on {self.resolve_topic_name(topic)}: a publisher offers a QoS this "
                f"subscription cannot use (policy id {info.last_policy_kind}, {info.total_count} so far); "
                f"no messages will arrive{hint}")

        return SubscriptionEventCallbacks(incompatible_qos=incompatible)

    def _publisher_events(self, topic: str) -> PublisherEventCallbacks:
        def incompatible(info) -> None:
            self.get_logger().error(
                f"incompatible QoS on {self.resolve_topic_name(topic)}: a subscriber requests a QoS this "
                f"reliable publisher does not offer (policy id {info.last_policy_kind}); it hears nothing")

        return PublisherEventCallbacks(incompatible_qos=incompatible)

    # -- subscriptions (parse, pair, plan the steps that became ready) -------------------------------
    def _warn(self, key: str, text: str, error: bool = False) -> None:
        """Log at most once per WARN_THROTTLE_S for each key.

        Throttled here rather than with rclpy's ``throttle_duration_sec``: rclpy inspects the caller's
        source for every call, throttled or not (about 5 ms with torch loaded), too slow for a hot path.
        """
        now = time.monotonic()
        if now - self.last_warning.get(key, -WARN_THROTTLE_S) >= WARN_THROTTLE_S:
            self.last_warning[key] = now
            (self.get_logger().error if error else self.get_logger().warning)(text)

    def _reject(self, topic: str, error: Exception) -> None:
        """Count a bad message and warn (throttled per topic)."""
        self.inputs_rejected += 1
        self._warn(topic, f"rejected a message on {self.resolve_topic_name(topic)}: {error}")

    def _run(self, ready: list[StepReady]) -> None:
        """Plan each answered step; a step that fails is counted and logged, never kills the node."""
        started_ns = time.monotonic_ns()
        for item in ready:
            try:
                self._plan(item, started_ns)
            except Exception as error:  # noqa: BLE001 - a bad step must not stop the planner
                self.inputs_rejected += 1
                self._warn("step failed", f"step {item.step} failed: {error}", error=True)

    def on_image(self, msg: Image) -> None:
        try:
            rgb = rgb_from_image_msg(msg)
        except InvalidInput as error:
            self._reject("camera/image_raw", error)
            return
        self._run(self.assembler.add_image(stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec), rgb))

    def on_detections(self, msg: String) -> None:
        try:
            detections = parse_detections(msg.data)
        except InvalidInput as error:
            self._reject("detections", error)
            return
        self.unknown_labels += sum(class_id_of_label(box["label"]) is None for box in detections.boxes)
        self._run(self.assembler.add_detections(detections))

    def on_instruction(self, msg: String) -> None:
        try:
            instruction = parse_instruction(msg.data)
            self.planner.reset(instruction)
        except InvalidInput as error:
            self._reject("instruction", error)
            return
        self.instruction = instruction
        self.episode_id = self._matching_episode_id()
        self.get_logger().info(f"new instruction: {instruction!r:.120}")
        self._run(self.assembler.reset(time.monotonic_ns()))

    def on_episode(self, msg: String) -> None:
        try:
            episode = parse_episode(msg.data)
        except InvalidInput as error:
            self._reject("alfred/episode", error)
            return
        self.episode_message = episode
        if self.instruction is not None:
            self.episode_id = self._matching_episode_id()

    def _matching_episode_id(self) -> str | None:
        """The alfred/episode id when that message is about the current instruction (or says nothing of it)."""
        said = self.episode_message.get("instruction")
        if not self.episode_message or (isinstance(said, str) and said.strip() != self.instruction):
            return None
        return self.episode_message["episode"]

    def on_executed(self, msg: String) -> None:
        try:
            report = parse_executed(msg.data)
        except InvalidInput as error:
            self._reject("hapfi/executed", error)
            return
        if self.trigger == "frame":
            self._warn("executed ignored", "ignoring hapfi/executed: trigger is 'frame'")
            return
        try:
            ready = self.assembler.request_next(report.stamp_ns, time.monotonic_ns())
        except InvalidInput as error:
            self._reject("hapfi/executed", error)
            return
        self.reports_failed += not report.success
        # A step still open is answered (stale) before the report joins the sub-goal history.
        self._run([item for item in ready if item.step != self.assembler.step])
        self.planner.executed(report.subgoal)
        self._run([item for item in ready if item.step == self.assembler.step])

    def on_poll(self) -> None:
        self._run(self.assembler.poll(time.monotonic_ns()))

    # -- planning ----------------------------------------------------------------------------------
    def _plan(self, ready: StepReady, started_ns: int) -> None:
        """Run HAPFI on the step's frame and publish the sub-goal.

        ``latency_ms``: from the callback that answered the step to the publish; ``inference_ms``: HAPFI's
        own step (frame encoding to logits), so that ``latency_ms - inference_ms`` is the node's own cost.
        """
        frame = ready.frame
        rgb = detections = width = height = None
        if frame is not None:
            rgb = np.ascontiguousarray(frame.rgb)
            height, width = rgb.shape[:2]
            if frame.detections is not None:
                detections = frame.detections.as_list()
                width, height = frame.detections.width, frame.detections.height
            elif self.assembler.needs_detections:
                detections = []
        inference_started_ns = time.monotonic_ns()
        prediction = self.planner.step(rgb=rgb, detections=detections, width=width, height=height)
        finished_ns = time.monotonic_ns()
        inference_ms, latency_ms = (finished_ns - inference_started_ns) / 1e6, (finished_ns - started_ns) / 1e6
        extra: dict[str, Any] = {} if self.episode_id is None else {"episode": self.episode_id}
        extra["step"] = ready.step
        reply = prediction.subgoal.to_dict(**extra)
        reply["scores"] = {key: round(float(score), 4) for key, score in prediction.scores.items()}
        if frame is not None:
            reply["stamp"] = ns_to_stamp(frame.stamp_ns)
        reply["latency_ms"] = round(latency_ms, 2)
        reply["inference_ms"] = round(inference_ms, 2)
        if ready.stale:
            reply["stale_frame"] = True
            self._warn("stale frame", f"step {ready.step}: no suitable frame in time, planned from the newest "
                       "(counted in /diagnostics stale_frame_steps)")
        self.subgoal_pub.publish(String(data=json.dumps(reply)))
        self.steps_planned += 1
        self.latencies_ms.append(latency_ms)
        if self.trigger == "frame":
            self.planner.executed(prediction.subgoal)
            # The newest buffered frame may answer the next step at once; otherwise the next frame will.
            self._run(self.assembler.request_next(None, time.monotonic_ns()))

    def publish_diagnostics(self) -> None:
        assembler = self.assembler
        values = {
            "steps_planned": self.steps_planned, "frames_received": assembler.frames_received,
            "frames_dropped": assembler.frames_dropped, "duplicate_frames": assembler.duplicates,
            "out_of_order_frames": assembler.out_of_order, "unknown_labels": self.unknown_labels,
            "stale_frame_steps": assembler.stale_steps, "superseded_requests": assembler.superseded,
            "inputs_rejected": self.inputs_rejected, "failed_reports": self.reports_failed,
            "episode": self.episode_id or "", "step": assembler.step, "waiting_for_frame": assembler.waiting,
        }
        latencies = np.array(self.latencies_ms) if self.latencies_ms else None
        values["latency_p50_ms"] = round(float(np.percentile(latencies, 50)), 2) if latencies is not None else ""
        values["latency_p99_ms"] = round(float(np.percentile(latencies, 99)), 2) if latencies is not None else ""
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if values["inputs_rejected"] or values["stale_frame_steps"]
            else DiagnosticStatus.OK,
            name=f"{self.get_name()}: planning", hardware_id="hapfi",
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
