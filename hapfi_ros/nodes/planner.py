# Copyright 2025 hapfi_ros developers. MIT License.
"""The ``hapfi_planner`` node: camera + detections + instruction + executed reports -> next sub-goal.

A thin rclpy shell around plain objects: :class:`~hapfi_ros.step_assembler.StepAssembler` decides
which frame answers which step (DESIGN §2), :class:`~hapfi_ros.history.StreamingPlanner` runs HAPFI.
Subscription callbacks only parse and pair messages (cheap, under a lock); inference runs on a worker
thread fed through a queue, so the executor keeps serving subscriptions during a step, and frames
arriving meanwhile only refresh the assembler's bounded buffer.

    ros2 run hapfi_ros planner --ros-args --params-file config/planner.yaml -p checkpoint:=models/hapfi-full
"""

from __future__ import annotations

import json
import queue
import sys
import threading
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
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import String

from hapfi_ros.model.inputs import class_id_of_label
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
#: Most tasks (resets, reports, steps) waiting for the inference worker; instructions and reports
#: arriving beyond this are rejected (counted), so a flood cannot grow the queue without bound.
MAX_PENDING_TASKS = 64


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
        self.lock = threading.Lock()
        self.tasks: queue.Queue = queue.Queue()
        self.instruction: str | None = None
        self.episode_message: dict[str, Any] = {}
        self.episode_id: str | None = None
        self.steps_planned = 0
        self.inputs_rejected = 0
        self.reports_failed = 0
        self.unknown_labels = 0
        self.latencies_ms: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.last_warning: dict[str, float] = {}

        reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        images = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=image_reliability)
        instruction = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=instruction_durability)
        self.subgoal_pub = self.create_publisher(String, "hapfi/subgoal", reliable,
                                                 event_callbacks=self._publisher_events("hapfi/subgoal"))
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", reliable)
        self.create_subscription(Image, "camera/image_raw", self.on_image, images,
                                 event_callbacks=self._subscription_events("camera/image_raw", "image_reliability"))
        self.create_subscription(String, "detections", self.on_detections, reliable,
                                 event_callbacks=self._subscription_events("detections"))
        self.create_subscription(String, "instruction", self.on_instruction, instruction,
                                 event_callbacks=self._subscription_events("instruction", "instruction_durability"))
        self.create_subscription(String, "hapfi/executed", self.on_executed, reliable,
                                 event_callbacks=self._subscription_events("hapfi/executed"))
        self.create_subscription(String, "alfred/episode", self.on_episode, latched,
                                 event_callbacks=self._subscription_events("alfred/episode"))
        self.create_timer(POLL_PERIOD_S, self.on_poll)
        self.create_timer(DIAGNOSTICS_PERIOD_S, self.publish_diagnostics)
        self.worker = threading.Thread(target=self._work, name="hapfi-inference", daemon=True)
        self.worker.start()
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

    # -- subscriptions (cheap: parse, pair, hand ready steps to the worker) ------------------------
    def _reject(self, topic: str, error: Exception) -> None:
        """Count a bad message; warn at most once per WARN_THROTTLE_S for each topic."""
        self.inputs_rejected += 1
        now = time.monotonic()
        if now - self.last_warning.get(topic, -WARN_THROTTLE_S) >= WARN_THROTTLE_S:
            self.last_warning[topic] = now
            self.get_logger().warning(f"rejected a message on {self.resolve_topic_name(topic)}: {error}")

    def _overloaded(self, topic: str) -> bool:
        """Reject (and count) a message that would queue more work while MAX_PENDING_TASKS wait."""
        pending = self.tasks.qsize()
        if pending < MAX_PENDING_TASKS:
            return False
        self._reject(topic, InvalidInput(f"{pending} tasks already wait for inference: messages arrive faster "
                                         "than the planner plans"))
        return True

    def _submit(self, ready: list[StepReady]) -> None:
        """Queue ready steps for the worker with the episode id they were asked for (called under the lock)."""
        now = time.monotonic_ns()
        for item in ready:
            self.tasks.put(("step", (item, self.episode_id), now))

    def on_image(self, msg: Image) -> None:
        try:
            rgb = rgb_from_image_msg(msg)
        except InvalidInput as error:
            self._reject("camera/image_raw", error)
            return
        stamp_ns = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
        with self.lock:
            self._submit(self.assembler.add_image(stamp_ns, rgb))

    def on_detections(self, msg: String) -> None:
        try:
            detections = parse_detections(msg.data)
        except InvalidInput as error:
            self._reject("detections", error)
            return
        unknown = sum(class_id_of_label(box["label"]) is None for box in detections.boxes)
        with self.lock:
            self.unknown_labels += unknown
            self._submit(self.assembler.add_detections(detections))

    def on_instruction(self, msg: String) -> None:
        try:
            instruction = parse_instruction(msg.data)
        except InvalidInput as error:
            self._reject("instruction", error)
            return
        if self._overloaded("instruction"):
            return
        with self.lock:
            self.instruction = instruction
            self.episode_id = self._matching_episode_id()
            self.tasks.put(("reset", instruction, 0))
            self._submit(self.assembler.reset(time.monotonic_ns()))
        self.get_logger().info(f"new instruction: {instruction!r:.120}")

    def on_episode(self, msg: String) -> None:
        try:
            episode = parse_episode(msg.data)
        except InvalidInput as error:
            self._reject("alfred/episode", error)
            return
        with self.lock:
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
            self.get_logger().warning("ignoring hapfi/executed: trigger is 'frame'",
                                      throttle_duration_sec=WARN_THROTTLE_S)
            return
        if self._overloaded("hapfi/executed"):
            return
        with self.lock:
            try:
                ready = self.assembler.request_next(report.stamp_ns, time.monotonic_ns())
            except InvalidInput as error:
                self._reject("hapfi/executed", error)
                return
            self.reports_failed += not report.success
            self.tasks.put(("executed", report.subgoal, 0))
            self._submit(ready)

    def on_poll(self) -> None:
        with self.lock:
            self._submit(self.assembler.poll(time.monotonic_ns()))

    # -- inference worker ------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            kind, item, queued_ns = self.tasks.get()
            if kind == "stop":
                return
            try:
                if kind == "reset":
                    self.planner.reset(item)
                elif kind == "executed":
                    self.planner.executed(item)
                else:
                    self._plan(*item, queued_ns)
            except Exception as error:  # noqa: BLE001 - a bad step must not kill the worker
                self.inputs_rejected += 1
                self.get_logger().error(f"{kind} failed: {error}", throttle_duration_sec=WARN_THROTTLE_S)

    def _plan(self, ready: StepReady, episode_id: str | None, queued_ns: int) -> None:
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
        prediction = self.planner.step(rgb=rgb, detections=detections, width=width, height=height)
        latency_ms = (time.monotonic_ns() - queued_ns) / 1e6
        extra: dict[str, Any] = {} if episode_id is None else {"episode": episode_id}
        extra["step"] = ready.step
        reply = prediction.subgoal.to_dict(**extra)
        reply["scores"] = {key: round(float(score), 4) for key, score in prediction.scores.items()}
        if frame is not None:
            reply["stamp"] = ns_to_stamp(frame.stamp_ns)
        reply["latency_ms"] = round(latency_ms, 2)
        if ready.stale:
            reply["stale_frame"] = True
            self.get_logger().warning(f"step {ready.step}: no suitable frame in time, planned from the newest")
        self.subgoal_pub.publish(String(data=json.dumps(reply)))
        with self.lock:
            self.steps_planned += 1
            self.latencies_ms.append(latency_ms)
        if self.trigger == "frame":
            self.planner.executed(prediction.subgoal)
            with self.lock:
                if ready.episode == self.assembler.episode:  # not when a new instruction came meanwhile
                    self._submit(self.assembler.request_next(None, time.monotonic_ns()))

    def publish_diagnostics(self) -> None:
        with self.lock:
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

    def destroy_node(self) -> None:
        self.tasks.put(("stop", None, 0))
        self.worker.join(timeout=5.0)
        super().destroy_node()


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
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
