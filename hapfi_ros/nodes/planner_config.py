"""The ``hapfi_planner`` configuration: its parameters, and what ``configure`` and ``activate`` make of them.

Each parameter has a type and default, allowed values, and a time when the node reads it, which
decides when it may change (``ros2 param set`` is refused, with the reason, at other times):

- ``startup``: read once at start-up (read-only);
- ``configure``: read by the ``configure`` transition (the model and the session are built from them):
  set while unconfigured; once configured, ``deactivate`` / ``cleanup``, set, ``configure`` again;
- ``activate``: read by ``activate`` (the subscriptions and their QoS): set while not active;
- ``runtime``: applied to the running session at once.

Ranges are ``IntegerRange`` / ``FloatingPointRange`` in the descriptors (rclpy enforces them); choices
are in each descriptor's ``additional_constraints`` and checked by :func:`check`. Defaults match
config/planner.yaml.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.engines import ENGINES
from hapfi_ros.nodes.messages import DETECTIONS_FORMATS, import_vision_msgs
from hapfi_ros.nodes.qos import camera_subscription, detections_subscription, instruction_subscription
from hapfi_ros.planning_session import TRIGGERS, PlanningSession
from hapfi_ros.ros_io import Detections, detections_from_vision_msg, parse_detections, parse_label_map

STARTUP, CONFIGURE, ACTIVATE, RUNTIME = "startup", "configure", "activate", "runtime"
WHEN = {STARTUP: "read at start-up (read-only)", CONFIGURE: "read by configure: set it while unconfigured",
        ACTIVATE: "read by activate: set it while not active", RUNTIME: "applied at once, in any state"}
RELIABILITIES = {"best_effort": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}
DURABILITIES = {"transient_local": DurabilityPolicy.TRANSIENT_LOCAL, "volatile": DurabilityPolicy.VOLATILE}


@dataclass(frozen=True)
class PlannerParameter:
    """One parameter: its default (which gives its type; a ``Parameter.Type`` for none), what it means, when
    it is read, what it allows."""

    name: str
    default: Any
    description: str
    read: str = CONFIGURE
    choices: tuple[str, ...] = ()
    #: Inclusive (lowest, highest) for numbers.
    bounds: tuple[float, float] | None = None

    def descriptor(self) -> ParameterDescriptor:
        """What ``ros2 param describe`` shows: the description, when it is read, the choices or the range."""
        constraints = WHEN[self.read] + (f"; one of: {', '.join(self.choices)}" if self.choices else "")
        descriptor = ParameterDescriptor(description=self.description, additional_constraints=constraints,
                                         read_only=self.read == STARTUP)
        if self.bounds is not None and isinstance(self.default, int):
            descriptor.integer_range = [IntegerRange(from_value=self.bounds[0], to_value=self.bounds[1], step=1)]
        elif self.bounds is not None:
            descriptor.floating_point_range = [FloatingPointRange(from_value=self.bounds[0], to_value=self.bounds[1])]
        return descriptor


PARAMETERS: tuple[PlannerParameter, ...] = (
    PlannerParameter("autostart", True, "configure and activate at start-up; false: wait for ros2 lifecycle set",
                     STARTUP),
    PlannerParameter("checkpoint", "", "HAPFI checkpoint folder or shipped name (hapfi-full, hapfi-lang, ...); "
                     "empty = the shipped models/hapfi-full"),
    PlannerParameter("device", "cpu", "torch device: cpu, cuda, cuda:0, ..."),
    PlannerParameter("threads", 1, "CPU threads for inference (torch's or ONNX Runtime's); 0 = one per core (two "
                     "threads are about 20 % faster on an idle machine and 10x slower when another process "
                     "holds one of two cores: benchmarks/threads.py)", bounds=(0, 1024)),
    PlannerParameter("engine", "torch", "what runs the model: torch, or onnxruntime (CPU only; the checkpoint's "
                     "model.onnx and instruction.onnx written by `hapfi export --checkpoint DIR`; 1.5x faster on one "
                     "thread, and needs no torch: docs/performance.md)", choices=ENGINES),
    PlannerParameter("history_length", 0, "l, the number of past steps averaged; 0 = the checkpoint's own",
                     bounds=(0, 10_000)),
    PlannerParameter("trigger", "executed", "executed: plan after each hapfi/executed report; frame: on every "
                     "new frame", choices=TRIGGERS),
    PlannerParameter("sync_slop_s", 0.02, "image and detections pair when their stamps differ by at most this (s)",
                     RUNTIME, bounds=(0.0, 10.0)),
    PlannerParameter("detections_required", True, "true: a frame waits for its detections (frame_timeout_s at "
                     "most); false: a frame whose detections have not come sync_slop_s after it is planned from "
                     "without boxes (a camera without a detector)", RUNTIME),
    PlannerParameter("frame_timeout_s", 2.0, "wait this long for a suitable frame, then plan from the newest "
                     "(stale_frame)", RUNTIME, bounds=(0.001, 3600.0)),
    PlannerParameter("score_threshold", 0.0, "detections scored below this are ignored (0: every box, as in "
                     "training)", RUNTIME, bounds=(0.0, 1.0)),
    PlannerParameter("image_reliability", "reliable", "camera QoS reliability: reliable (a best-effort "
                     "subscription got 11 of 50 single 920 KB frames across processes, reliable 50: "
                     "docs/debug_image.md); best_effort for a camera driver that publishes best effort",
                     ACTIVATE, choices=tuple(RELIABILITIES)),
    PlannerParameter("detections_format", "json", "detections: std_msgs/String JSON or vision_msgs/Detection2DArray",
                     ACTIVATE, choices=DETECTIONS_FORMATS),
    PlannerParameter("detections_reliability", "reliable", "detections QoS reliability (must suit the detector)",
                     ACTIVATE, choices=tuple(RELIABILITIES)),
    PlannerParameter("label_map", Parameter.Type.STRING_ARRAY, "detector labels or class ids to object names, "
                     "[\"0=Apple\", \"tv=Television\", ...], for JSON and vision_msgs detections (unset: the "
                     "labels are object names)", ACTIVATE),
    PlannerParameter("instruction_durability", "transient_local", "instruction QoS durability (volatile hears "
                     "plain publishers such as ros2 topic pub)", ACTIVATE, choices=tuple(DURABILITIES)),
)
BY_NAME = {parameter.name: parameter for parameter in PARAMETERS}


def _refusal(spec: PlannerParameter, value: Any, configured: bool, active: bool) -> str | None:
    if spec.choices and value not in spec.choices:
        return f"{spec.name} must be one of {', '.join(spec.choices)}, got {value!r}"
    try:
        if spec.name == "label_map":
            parse_label_map(value or [])
        elif spec.name == "detections_format" and value == "vision_msgs":
            import_vision_msgs()
    except InvalidInput as error:
        return f"{spec.name}: {error}"
    if spec.read == CONFIGURE and configured:
        return (f"{spec.name} is read by configure and the planner is configured: deactivate, cleanup, set it, "
                "configure (ros2 lifecycle set <node> cleanup ...)")
    if spec.read == ACTIVATE and active:
        return f"{spec.name} is read by activate and the planner is active: deactivate, set it, activate"
    return None


def check(parameters: list[Parameter], configured: bool, active: bool) -> SetParametersResult:
    """The node's on-set callback: refuse a value outside the choices, or a parameter that cannot change in
    this state, saying why. Types and ranges are rclpy's to check; rclpy's own (``use_sim_time``) pass."""
    for parameter in parameters:
        spec = BY_NAME.get(parameter.name)
        reason = None if spec is None else _refusal(spec, parameter.value, configured, active)
        if reason is not None:
            return SetParametersResult(successful=False, reason=reason)
    return SetParametersResult(successful=True)


class StartupError(Exception):
    """The planner cannot start or be configured (bad parameter, bad checkpoint); the message says what to do."""


def load_planner(checkpoint: str, device: str, history_length: int, score_threshold: float, threads: int = 0,
                 engine: str = "torch"):
    """(streaming planner, model config, folder) of a checkpoint folder ('' = the shipped default), inference
    on ``threads`` CPU threads (0: one per core) by ``engine`` (``engines.ENGINES``;
    ``StreamingPlanner.from_checkpoint``: onnxruntime imports no torch).

    Finds the checkpoint first (a wrong name fails before torch loads, which takes seconds), then imports the
    planner on the first call: the unconfigured node has not loaded it.
    """
    from hapfi_ros.paths import find_shipped_model

    try:
        folder = find_shipped_model(checkpoint)
    except FileNotFoundError as error:
        raise StartupError(f"cannot load the checkpoint: {error}; pass a folder or one of those names with "
                           "--ros-args -p checkpoint:=NAME") from None
    from hapfi_ros.model.checkpoint import CheckpointError
    from hapfi_ros.streaming import StreamingPlanner

    try:
        planner = StreamingPlanner.from_checkpoint(folder, engine, device, threads, history_length or None,
                                                   score_threshold)
    except (CheckpointError, FileNotFoundError, NotADirectoryError, RuntimeError) as error:
        raise StartupError(f"cannot load the checkpoint: {error}; pass one with "
                           "--ros-args -p checkpoint:=<folder or shipped name>") from None
    except InvalidInput as error:
        other = "onnxruntime" if engine == "torch" else "torch"
        raise StartupError(f"cannot start engine {engine}: {error} (or -p engine:={other})") from None
    return planner, planner.config, folder


def build_session(value: Callable[[str], Any], logger: Any,
                  resolve: Callable[[str], str]) -> tuple[PlanningSession, str]:
    """What ``configure`` builds from the parameters (``value(name)``): the session, and a line for the log."""
    planner, config, folder = load_planner(value("checkpoint"), value("device"), value("history_length"),
                                           value("score_threshold"), value("threads"), value("engine"))
    session = PlanningSession(planner, uses_vision=config.uses_vision, uses_boxes=config.uses_boxes,
                              trigger=value("trigger"), sync_slop_s=value("sync_slop_s"),
                              frame_timeout_s=value("frame_timeout_s"),
                              detections_required=value("detections_required"), logger=logger, resolve=resolve)
    check = ", frames checked against their detections" if config.uses_frame_check else ""
    return session, (f"{folder} ({config.row} row{check}, l={planner.history_length}) on {value('device')} "
                     f"({value('threads') or 'all'} CPU threads, engine {value('engine')}), trigger {value('trigger')}")


def subscription_qos(value: Callable[[str], Any]) -> tuple[QoSProfile, QoSProfile, QoSProfile]:
    """What ``activate`` subscribes with, from the parameters: the camera's, the detections' and the
    instruction's QoS."""
    return (camera_subscription(RELIABILITIES[value("image_reliability")]),
            detections_subscription(RELIABILITIES[value("detections_reliability")]),
            instruction_subscription(DURABILITIES[value("instruction_durability")]))


def detections_input(value: Callable[[str], Any]) -> tuple[type, Callable[[Any], Detections]]:
    """What ``activate`` subscribes to on ``detections`` (the message type) and how it reads it, labels
    through ``label_map``."""
    label_map = parse_label_map(value("label_map") or [])
    if value("detections_format") == "json":
        return String, lambda msg: parse_detections(msg.data, label_map)
    return import_vision_msgs().Detection2DArray, lambda msg: detections_from_vision_msg(msg, label_map)
