"""The planner's protocol (docs/design.md §2) as one plain object: parsed inputs in, sub-goal replies out.

:class:`PlanningSession` owns the :class:`~hapfi_ros.step_assembler.StepAssembler` (which frame answers
which step), the streaming planner (HAPFI and its cached history), the counters and the reply schema.
A node, an offline executor or a test feeds it parsed inputs with the monotonic time each arrived
(``now_ns``) and gets back the ``hapfi/subgoal`` replies to publish, as dicts::

    session = PlanningSession(planner, uses_vision=True, uses_boxes=True)
    session.on_instruction("Put a washed apple in the fridge.", now_ns)      # opens step 0
    replies = session.on_image(stamp_ns, rgb, now_ns) + session.on_detections(detections, now_ns)

No ROS and no torch here: the planner is anything with ``reset`` / ``step`` / ``executed`` and a
``score_threshold`` (:class:`~hapfi_ros.streaming.StreamingPlanner`). The session reads its clock only to
time inference. Not thread-safe: the node calls it from its one executor thread.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from hapfi_ros.errors import InvalidInput
from hapfi_ros.ros_io import Detections, ExecutedReport, ns_to_stamp
from hapfi_ros.step_assembler import StepAssembler, StepReady
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.topics import EXECUTED, INSTRUCTION
from hapfi_ros.vocab import class_id_of_label

TRIGGERS = ("executed", "frame")
#: Settings :meth:`PlanningSession.update` changes while the session runs.
RUNTIME_SETTINGS = ("score_threshold", "frame_timeout_s", "sync_slop_s")
WARN_THROTTLE_NS = 5_000_000_000
LATENCY_WINDOW = 500


def _ns(seconds: float) -> int:
    return int(seconds * 1e9)


class StepPlanner(Protocol):
    """What the session needs of :class:`~hapfi_ros.streaming.StreamingPlanner`."""

    score_threshold: float

    def reset(self, instruction: str) -> None: ...

    def executed(self, subgoal: SubGoal, success: bool = True, reason: str = "") -> None: ...

    def step(self, rgb: np.ndarray | None = None, detections: list[dict] | None = None,
             width: int | None = None, height: int | None = None) -> Any: ...


class PlanningSession:
    """One planner's episodes: which frame answers which step, HAPFI on it, the reply (module docstring)."""

    def __init__(self, planner: StepPlanner, *, uses_vision: bool, uses_boxes: bool, trigger: str = "executed",
                 sync_slop_s: float = 0.02, frame_timeout_s: float = 2.0, logger: Any = None,
                 resolve: Callable[[str], str] = str, clock: Callable[[], int] = time.monotonic_ns) -> None:
        """``uses_vision`` / ``uses_boxes``: what the model's row reads; ``logger``: anything with ``info``,
        ``warning`` and ``error`` (an rclpy or a ``logging`` logger); ``resolve``: a topic's full name, for
        the log (the node's ``resolve_topic_name``)."""
        if trigger not in TRIGGERS:
            raise InvalidInput(f"trigger must be one of {', '.join(TRIGGERS)}, got {trigger!r}")
        self.planner = planner
        self.trigger = trigger
        self.assembler = StepAssembler(
            _ns(sync_slop_s), _ns(frame_timeout_s),
            # Planning on frames needs frames, also for a row that does not look at them.
            needs_image=uses_vision or trigger == "frame", needs_detections=uses_boxes,
            pick_newest=trigger == "frame")
        self.logger = logger if logger is not None else logging.getLogger(__name__)
        self.resolve = resolve
        self.clock = clock
        self.instruction: str | None = None
        self.episode_message: dict[str, Any] = {}
        self.episode_id: str | None = None
        self.steps_planned = 0
        self.inputs_rejected = 0
        self.failed_reports = 0
        self.unknown_labels = 0
        self.missed_reports = 0
        self.repeated_reports = 0
        self.latencies_ms: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._last_warning_ns: dict[str, int] = {}

    # -- inputs --------------------------------------------------------------------------------------
    def on_instruction(self, instruction: str, now_ns: int) -> list[dict[str, Any]]:
        """A new instruction: a new episode (history emptied), step 0 asked for."""
        try:
            self.planner.reset(instruction)
        except InvalidInput as error:
            self.reject(INSTRUCTION, error, now_ns)
            return []
        self.instruction = instruction
        self.episode_id = self._matching_episode_id()
        self.logger.info(f"new instruction: {instruction!r:.120}")
        return self._plan_all(self.assembler.reset(now_ns), now_ns)

    def on_episode(self, episode: dict[str, Any]) -> None:
        """``alfred/episode`` metadata: its id goes into the replies while it is about this instruction."""
        self.episode_message = episode
        if self.instruction is not None:
            self.episode_id = self._matching_episode_id()

    def on_image(self, stamp_ns: int, rgb: np.ndarray, now_ns: int) -> list[dict[str, Any]]:
        """A camera image ((H, W, 3) uint8) stamped ``stamp_ns``."""
        return self._plan_all(self.assembler.add_image(stamp_ns, rgb), now_ns)

    def on_detections(self, detections: Detections, now_ns: int) -> list[dict[str, Any]]:
        """A detections message; labels outside the vocabulary are counted (the model ignores them)."""
        self.unknown_labels += sum(class_id_of_label(box["label"]) is None for box in detections.boxes)
        return self._plan_all(self.assembler.add_detections(detections), now_ns)

    def on_executed(self, report: ExecutedReport, now_ns: int) -> list[dict[str, Any]]:
        """The robot finished a sub-goal: the planner learns of it and whether it succeeded (a refused one does
        not join the history), and the next step is asked for.

        A report that names its step is checked against the session's count: one for a step already
        done is a repeat (counted, ignored); one past the current step means reports were lost (counted),
        and the step after the report's is asked for, so later steps keep the robot's numbering.
        """
        if self.trigger == "frame":
            self._warn("executed ignored", f"ignoring {EXECUTED}: trigger is 'frame'", now_ns)
            return []
        current = self.assembler.step
        if report.step is not None and report.step < current:
            self.repeated_reports += 1
            self._warn("repeated report", f"{EXECUTED}: a report for step {report.step} again (step {current} "
                       "is planned): ignored, counted in /diagnostics repeated_reports", now_ns)
            return []
        try:
            ready = self.assembler.request_next(report.stamp_ns, now_ns, None if report.step is None
                                                else report.step + 1)
        except InvalidInput as error:
            self.reject(EXECUTED, error, now_ns)
            return []
        if report.step is not None and report.step > current:
            self.missed_reports += report.step - current
            self._warn("missed reports", f"{EXECUTED}: a report for step {report.step} after step {current}: "
                       f"{report.step - current} report(s) missed, planning step {report.step + 1} "
                       "(counted in /diagnostics missed_reports)", now_ns)
        self.failed_reports += not report.success
        # A step still open is answered (stale) before the report joins the sub-goal history.
        replies = self._plan_all([item for item in ready if item.step != self.assembler.step], now_ns)
        self.planner.executed(report.subgoal, not report.refused, report.reason)
        return replies + self._plan_all([item for item in ready if item.step == self.assembler.step], now_ns)

    def poll(self, now_ns: int) -> list[dict[str, Any]]:
        """Call periodically: a step that waited ``frame_timeout_s`` is answered from the newest frame."""
        return self._plan_all(self.assembler.poll(now_ns), now_ns)

    def reject(self, topic: str, error: Exception, now_ns: int) -> None:
        """A message on ``topic`` that cannot be used: counted, and warned about (throttled per topic)."""
        self.inputs_rejected += 1
        self._warn(topic, f"rejected a message on {self.resolve(topic)}: {error}", now_ns)

    def update(self, name: str, value: float) -> None:
        """Change one of :data:`RUNTIME_SETTINGS` (already validated) from now on."""
        if name == "score_threshold":
            self.planner.score_threshold = value
        elif name == "frame_timeout_s":
            self.assembler.frame_timeout_ns = _ns(value)
        elif name == "sync_slop_s":
            self.assembler.sync_slop_ns = _ns(value)
        else:
            raise KeyError(f"{name} is not a runtime setting; those are {', '.join(RUNTIME_SETTINGS)}")

    # -- what the node publishes -----------------------------------------------------------------------
    def diagnostics(self) -> dict[str, Any]:
        """The values of the planner's ``/diagnostics`` status."""
        assembler = self.assembler
        values: dict[str, Any] = {
            "steps_planned": self.steps_planned, "frames_received": assembler.frames_received,
            "frames_dropped": assembler.frames_dropped, "duplicate_frames": assembler.duplicates,
            "out_of_order_frames": assembler.out_of_order, "unknown_labels": self.unknown_labels,
            "stale_frame_steps": assembler.stale_steps, "superseded_requests": assembler.superseded,
            "inputs_rejected": self.inputs_rejected, "failed_reports": self.failed_reports,
            "missed_reports": self.missed_reports, "repeated_reports": self.repeated_reports,
            "episode": self.episode_id or "", "step": assembler.step, "waiting_for_frame": assembler.waiting,
        }
        latencies = np.array(self.latencies_ms) if self.latencies_ms else None
        for percentile in (50, 99):
            values[f"latency_p{percentile}_ms"] = (
                "" if latencies is None else round(float(np.percentile(latencies, percentile)), 2))
        return values

    @property
    def degraded(self) -> bool:
        """Whether ``/diagnostics`` says WARN: input was rejected, reports were lost or repeated, or a step
        was planned from a stale frame."""
        return bool(self.inputs_rejected or self.missed_reports or self.repeated_reports
                    or self.assembler.stale_steps)

    # -- planning ------------------------------------------------------------------------------------
    def _matching_episode_id(self) -> str | None:
        """The alfred/episode id when that message is about the current instruction (or says nothing of it)."""
        said = self.episode_message.get("instruction")
        if not self.episode_message or (isinstance(said, str) and said.strip() != self.instruction):
            return None
        return self.episode_message["episode"]

    def _warn(self, key: str, text: str, now_ns: int, level: str = "warning") -> None:
        """Log at most once per 5 s for each key.

        Throttled here rather than with rclpy's ``throttle_duration_sec``: rclpy inspects the caller's
        source for every call, throttled or not (benchmarks/README.md), too slow for a hot path.
        """
        last = self._last_warning_ns.get(key)
        if last is None or now_ns - last >= WARN_THROTTLE_NS:
            self._last_warning_ns[key] = now_ns
            getattr(self.logger, level)(text)

    def _plan_all(self, ready: list[StepReady], now_ns: int) -> list[dict[str, Any]]:
        """Plan each answered step; a step that fails is counted and logged, never stops the planner."""
        replies = []
        for item in ready:
            try:
                replies += self._plan(item, now_ns)
            except Exception as error:  # noqa: BLE001 - a bad step must not stop the planner
                self.inputs_rejected += 1
                self._warn("step failed", f"step {item.step} failed: {error}", now_ns, "error")
        return replies

    def _plan(self, ready: StepReady, now_ns: int) -> list[dict[str, Any]]:
        """Run HAPFI on the step's frame: its reply, and in ``trigger: frame`` the next steps' too.

        ``latency_ms``: from the arrival of the input that answered the step to the reply; ``inference_ms``:
        HAPFI's own step (frame encoding to logits), so ``latency_ms - inference_ms`` is the node's cost.
        """
        frame = ready.frame
        rgb = detections = width = height = None
        if frame is not None:
            rgb = np.ascontiguousarray(frame.rgb)
            height, width = rgb.shape[:2]
            if frame.detections is not None:
                detections = frame.detections.as_list()
                if frame.detections.width is not None:  # JSON detections say their image's size
                    width, height = frame.detections.width, frame.detections.height
            elif self.assembler.needs_detections:
                detections = []
        started_ns = self.clock()
        prediction = self.planner.step(rgb=rgb, detections=detections, width=width, height=height)
        finished_ns = self.clock()
        latency_ms = (finished_ns - now_ns) / 1e6
        extra = {"step": ready.step} if self.episode_id is None else {"episode": self.episode_id, "step": ready.step}
        reply = prediction.subgoal.to_dict(**extra)
        reply["scores"] = {key: round(float(score), 4) for key, score in prediction.scores.items()}
        if frame is not None:
            reply["stamp"] = ns_to_stamp(frame.stamp_ns)
        reply["latency_ms"] = round(latency_ms, 2)
        reply["inference_ms"] = round((finished_ns - started_ns) / 1e6, 2)
        if ready.stale:
            reply["stale_frame"] = True
            self._warn("stale frame", f"step {ready.step}: no suitable frame in time, planned from the newest "
                       "(counted in /diagnostics stale_frame_steps)", finished_ns)
        self.steps_planned += 1
        self.latencies_ms.append(latency_ms)
        replies = [reply]
        if self.trigger == "frame":
            self.planner.executed(prediction.subgoal)
            # The newest buffered frame may answer the next step at once; otherwise the next frame will.
            replies += self._plan_all(self.assembler.request_next(None, finished_ns), finished_ns)
        return replies
