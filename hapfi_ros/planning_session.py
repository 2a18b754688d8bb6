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

When a step cannot be paired as it should, the warning names the missing piece (no detections for the
frame, no frame for the detections, no new frame after the report) and the stamps it compared;
:meth:`PlanningSession.health` says which counters grew in the last ``HEALTH_WINDOW_S`` and why, and is
OK again once none did.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from hapfi_ros.errors import InvalidInput
from hapfi_ros.ros_io import Detections, ExecutedReport, Instruction, ns_to_stamp
from hapfi_ros.step_assembler import NO_DETECTIONS, Frame, StepAssembler, StepReady
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.topics import CAMERA, DETECTIONS, EXECUTED, INSTRUCTION
from hapfi_ros.vocab import class_id_of_label

TRIGGERS = ("executed", "frame")
#: Settings :meth:`PlanningSession.update` changes while the session runs.
RUNTIME_SETTINGS = ("score_threshold", "frame_timeout_s", "sync_slop_s", "detections_required")
WARN_THROTTLE_NS = 5_000_000_000
LATENCY_WINDOW = 500
#: /diagnostics says WARN while one of these counters grew in the last HEALTH_WINDOW_S seconds.
PROBLEM_COUNTERS = ("stale_frame_steps", "inputs_rejected", "missed_reports", "repeated_reports",
                    "detections_dropped", "late_detections")
HEALTH_WINDOW_S = 30
#: /diagnostics also says WARN while the frame check withdrew the frame of more than this share of the window's
#: steps (at least WITHDRAWN_MIN_STEPS of them): a camera unlike the training frames, not the check's rare
#: false alarm (2 % of the training frames).
WITHDRAWN_SHARE = 0.5
WITHDRAWN_MIN_STEPS = 3
#: Events the window holds at most (a flood of bad input fills it; the WARN stays while it lasts).
HEALTH_EVENTS = 10_000
#: Unknown detection labels warned about (each once); a detector with ever new labels is not warned past it.
MAX_WARNED_LABELS = 100


def _ns(seconds: float) -> int:
    return int(seconds * 1e9)


def _mostly_withdrawn(withdrawn: int, steps: int) -> bool:
    return steps >= WITHDRAWN_MIN_STEPS and withdrawn > WITHDRAWN_SHARE * steps


def _seconds(stamp_ns: int) -> str:
    return f"{stamp_ns / 1e9:.3f} s"


@dataclass(frozen=True)
class PlannedStep:
    """The last step planned, for the debug image: its frame (None for a row without vision) and its reply."""

    frame: Frame | None
    reply: dict[str, Any]


class StepPlanner(Protocol):
    """What the session needs of :class:`~hapfi_ros.streaming.StreamingPlanner`."""

    score_threshold: float

    def reset(self, instruction: str, steps: Sequence[str] = ()) -> None: ...

    def executed(self, subgoal: SubGoal, success: bool = True, reason: str = "") -> None: ...

    def step(self, rgb: np.ndarray | None = None, detections: list[dict] | None = None,
             width: int | None = None, height: int | None = None) -> Any: ...


class PlanningSession:
    """One planner's episodes: which frame answers which step, HAPFI on it, the reply (module docstring)."""

    def __init__(self, planner: StepPlanner, *, uses_vision: bool, uses_boxes: bool, trigger: str = "executed",
                 sync_slop_s: float = 0.02, frame_timeout_s: float = 2.0, detections_required: bool = True,
                 logger: Any = None, resolve: Callable[[str], str] = str,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        """``uses_vision`` / ``uses_boxes``: what the model's row reads; ``detections_required`` false: a frame
        whose detections have not come ``sync_slop_s`` after it is planned from without boxes; ``logger``:
        anything with ``info``, ``warning`` and ``error`` (an rclpy or a ``logging`` logger); ``resolve``: a
        topic's full name, for the log (the node's ``resolve_topic_name``)."""
        if trigger not in TRIGGERS:
            raise InvalidInput(f"trigger must be one of {', '.join(TRIGGERS)}, got {trigger!r}")
        self.planner = planner
        self.trigger = trigger
        self.assembler = StepAssembler(
            _ns(sync_slop_s), _ns(frame_timeout_s),
            # Planning on frames needs frames, also for a row that does not look at them.
            needs_image=uses_vision or trigger == "frame", needs_detections=uses_boxes,
            pick_newest=trigger == "frame", detections_required=detections_required)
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
        self.frames_withdrawn = 0
        self.latencies_ms: deque[float] = deque(maxlen=LATENCY_WINDOW)
        #: For the debug image: the last step planned, and the episode's last report with success false.
        self.last_planned: PlannedStep | None = None
        self.last_failure: ExecutedReport | None = None
        self._last_warning_ns: dict[str, int] = {}
        self._warned_labels: set[str] = set()
        #: (now_ns, counter, cause, count) of the last HEALTH_WINDOW_S, what health() reads.
        self._recent: deque[tuple[int, str, str, int]] = deque(maxlen=HEALTH_EVENTS)

    # -- inputs --------------------------------------------------------------------------------------
    def on_instruction(self, instruction: Instruction | str, now_ns: int) -> list[dict[str, Any]]:
        """A new instruction (``ros_io.parse_instruction``'s, or the goal as text): a new episode (history
        emptied), step 0 asked for. Its step-by-step instructions go to the planner, which reads them where its
        model was trained with them (``instructions: goal+steps``)."""
        if isinstance(instruction, str):
            instruction = Instruction(instruction)
        try:
            self.planner.reset(instruction.goal, instruction.steps)
        except InvalidInput as error:
            self.reject(INSTRUCTION, error, now_ns)
            return []
        self.instruction = instruction.goal
        self.last_failure = None
        self.episode_id = self._matching_episode_id()
        steps = f" and {len(instruction.steps)} step-by-step instructions" if instruction.steps else ""
        self.logger.info(f"new instruction: {instruction.goal!r:.120}{steps}")
        return self._plan_all(self.assembler.reset(now_ns), now_ns)

    def on_episode(self, episode: dict[str, Any]) -> None:
        """``alfred/episode`` metadata: its id goes into the replies while it is about this instruction."""
        self.episode_message = episode
        if self.instruction is not None:
            self.episode_id = self._matching_episode_id()

    def on_image(self, stamp_ns: int, rgb: np.ndarray, now_ns: int) -> list[dict[str, Any]]:
        """A camera image ((H, W, 3) uint8) stamped ``stamp_ns``."""
        return self._plan_all(self.assembler.add_image(stamp_ns, rgb, now_ns), now_ns)

    def on_detections(self, detections: Detections, now_ns: int) -> list[dict[str, Any]]:
        """A detections message; labels outside the vocabulary are counted and each warned about once (the
        model ignores them)."""
        assembler = self.assembler
        unknown = [box["label"] for box in detections.boxes if class_id_of_label(box["label"]) is None]
        self.unknown_labels += len(unknown)
        if assembler.needs_detections:
            self._warn_unknown_labels(unknown)
        dropped, late = assembler.detections_dropped, assembler.late_detections
        replies = self._plan_all(assembler.add_detections(detections), now_ns)
        if assembler.detections_dropped > dropped:
            self._note("detections_dropped", "no camera frame within sync_slop_s", now_ns)
            self._warn("no frame", f"dropped {self._no_frame(assembler.dropped_detections_ns)}", now_ns)
        if assembler.late_detections > late:
            self._note("late_detections", "after their frame was planned from alone", now_ns)
            self._warn("late detections", f"detections at {_seconds(detections.stamp_ns)} came more than "
                       f"sync_slop_s={self._slop_s()} s after their frame, which was planned from without them "
                       "(detections_required is false); raise sync_slop_s to wait for this detector", now_ns)
        return replies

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
            self._note("repeated_reports", "", now_ns)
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
            self._note("missed_reports", "", now_ns, report.step - current)
            self._warn("missed reports", f"{EXECUTED}: a report for step {report.step} after step {current}: "
                       f"{report.step - current} report(s) missed, planning step {report.step + 1} "
                       "(counted in /diagnostics missed_reports)", now_ns)
        self.failed_reports += not report.success
        if not report.success:
            self.last_failure = report
        # A step still open is answered (stale) before the report joins the sub-goal history.
        replies = self._plan_all([item for item in ready if item.step != self.assembler.step], now_ns)
        self.planner.executed(report.subgoal, not report.refused, report.reason)
        return replies + self._plan_all([item for item in ready if item.step == self.assembler.step], now_ns)

    def poll(self, now_ns: int) -> list[dict[str, Any]]:
        """Call periodically: a step that waited ``frame_timeout_s`` is answered from the newest frame, and one
        with no frame to answer it is warned about, naming what is missing."""
        replies = self._plan_all(self.assembler.poll(now_ns), now_ns)
        if self.assembler.overdue_ns(now_ns):
            self._warn("no frame", f"step {self.assembler.step} waits: {self._missing_frame()}", now_ns)
        return replies

    def reject(self, topic: str, error: Exception, now_ns: int) -> None:
        """A message on ``topic`` that cannot be used: counted, and warned about (throttled per topic)."""
        self.inputs_rejected += 1
        self._note("inputs_rejected", self.resolve(topic), now_ns)
        self._warn(topic, f"rejected a message on {self.resolve(topic)}: {error}", now_ns)

    def update(self, name: str, value: Any) -> None:
        """Change one of :data:`RUNTIME_SETTINGS` (already validated) from now on."""
        if name == "score_threshold":
            self.planner.score_threshold = value
        elif name == "frame_timeout_s":
            self.assembler.frame_timeout_ns = _ns(value)
        elif name == "sync_slop_s":
            self.assembler.sync_slop_ns = _ns(value)
        elif name == "detections_required":
            self.assembler.detections_required = bool(value)
        else:
            raise KeyError(f"{name} is not a runtime setting; those are {', '.join(RUNTIME_SETTINGS)}")

    # -- what the node publishes -----------------------------------------------------------------------
    def diagnostics(self) -> dict[str, Any]:
        """The values of the planner's ``/diagnostics`` status."""
        assembler = self.assembler
        values: dict[str, Any] = {
            "steps_planned": self.steps_planned, "frames_received": assembler.frames_received,
            "frames_dropped": assembler.frames_dropped, "detections_dropped": assembler.detections_dropped,
            "frames_without_detections": assembler.frames_without_detections,
            "late_detections": assembler.late_detections, "duplicate_frames": assembler.duplicates,
            "out_of_order_frames": assembler.out_of_order, "unknown_labels": self.unknown_labels,
            "stale_frame_steps": assembler.stale_steps, "superseded_requests": assembler.superseded,
            "inputs_rejected": self.inputs_rejected, "failed_reports": self.failed_reports,
            "missed_reports": self.missed_reports, "repeated_reports": self.repeated_reports,
            "frames_withdrawn": self.frames_withdrawn,
            "episode": self.episode_id or "", "step": assembler.step, "waiting_for_frame": assembler.waiting,
        }
        latencies = np.array(self.latencies_ms) if self.latencies_ms else None
        for percentile in (50, 99):
            values[f"latency_p{percentile}_ms"] = (
                "" if latencies is None else round(float(np.percentile(latencies, percentile)), 2))
        return values

    def health(self, now_ns: int) -> tuple[bool, str]:
        """``/diagnostics``' level and message: WARN (True) while a step waits past ``frame_timeout_s`` or one of
        :data:`PROBLEM_COUNTERS` grew in the last :data:`HEALTH_WINDOW_S` seconds, the message naming each
        with its cause, e.g. ``stale_frame_steps: 3 of 12 steps in the last 30 s (no detections within
        sync_slop_s)``, or most of its frames were withdrawn (:data:`WITHDRAWN_SHARE`); OK (False) once none
        did. The lifetime counters are :meth:`diagnostics`' values."""
        counts = self._window_counts(now_ns)
        steps = counts.pop(("steps_planned", ""), 0)
        withdrawn = counts.pop(("frames_withdrawn", ""), 0)
        problems = []
        overdue_ns = self.assembler.overdue_ns(now_ns)
        if overdue_ns:
            waited_s = (overdue_ns + self.assembler.frame_timeout_ns) / 1e9
            problems.append(f"waiting_for_frame: step {self.assembler.step} for {waited_s:.1f} s "
                            f"({self._missing_frame(short=True)})")
        for counter in PROBLEM_COUNTERS:
            causes = {cause: count for (name, cause), count in counts.items() if name == counter}
            if not causes:
                continue
            of_steps = f" of {steps} steps" if counter == "stale_frame_steps" else ""
            named = [cause if len(causes) == 1 else f"{cause}: {count}" for cause, count in causes.items() if cause]
            problems.append(f"{counter}: {sum(causes.values())}{of_steps} in the last {HEALTH_WINDOW_S} s"
                            + (f" ({', '.join(named)})" if named else ""))
        if _mostly_withdrawn(withdrawn, steps):
            problems.append(f"frames_withdrawn: {withdrawn} of {steps} steps in the last {HEALTH_WINDOW_S} s "
                            "(frames that do not show what their detections say, planned as with no frame)")
        if problems:
            return True, "; ".join(problems)
        return False, f"{self.steps_planned} steps planned, {steps} in the last {HEALTH_WINDOW_S} s"

    # -- planning ------------------------------------------------------------------------------------
    def _matching_episode_id(self) -> str | None:
        """The alfred/episode id when that message is about the current instruction (or says nothing of it)."""
        said = self.episode_message.get("instruction")
        if not self.episode_message or (isinstance(said, str) and said.strip() != self.instruction):
            return None
        return self.episode_message["episode"]

    def _note(self, counter: str, cause: str, now_ns: int, count: int = 1) -> None:
        """Remember that ``counter`` grew by ``count`` because of ``cause``, for :meth:`health`."""
        self._recent.append((now_ns, counter, cause, count))

    def _window_counts(self, now_ns: int) -> Counter[tuple[str, str]]:
        """How much each (counter, cause) grew in the last ``HEALTH_WINDOW_S`` (older events forgotten)."""
        while self._recent and now_ns - self._recent[0][0] > _ns(HEALTH_WINDOW_S):
            self._recent.popleft()
        counts: Counter[tuple[str, str]] = Counter()
        for _, counter, cause, count in self._recent:
            counts[counter, cause] += count
        return counts

    def _warn_unknown_labels(self, labels: Iterable[str]) -> None:
        for label in dict.fromkeys(labels):
            if label not in self._warned_labels and len(self._warned_labels) < MAX_WARNED_LABELS:
                self._warned_labels.add(label)
                self.logger.warning(
                    f"detections label {label!r} is not an object the model knows: its boxes are ignored (counted "
                    f"in /diagnostics unknown_labels); map it with the label_map parameter, e.g. "
                    f"label_map:=\"['{label}=<object name>']\" (warned once per label)")

    def _slop_s(self) -> float:
        return self.assembler.sync_slop_ns / 1e9

    def _no_frame(self, detections_ns: int) -> str:
        """What the warnings say of detections without a camera frame."""
        assembler = self.assembler
        image = ("no camera frame since the instruction" if assembler.newest_image_ns is None else
                 f"the newest frame is at {_seconds(assembler.newest_image_ns)}, stamps off by "
                 f"{(assembler.newest_image_ns - detections_ns) / 1e9:+.3f} s")
        return (f"detections at {_seconds(detections_ns)} have no camera frame within sync_slop_s={self._slop_s()} s "
                f"({image}); is the camera publishing on {self.resolve(CAMERA)}? (a best-effort camera "
                "subscription, image_reliability, loses large frames)")

    def _missing_frame(self, short: bool = False) -> str:
        """What a step that has no frame at all lacks (``short``: in a few words, for /diagnostics)."""
        detections_ns = self.assembler.newest_detections_ns
        if detections_ns is not None:
            return "detections without a camera frame" if short else self._no_frame(detections_ns)
        if short:
            return "no camera frame since the instruction"
        return (f"no camera frame since the instruction; is the camera publishing on {self.resolve(CAMERA)}?"
                + (f" (and no detections on {self.resolve(DETECTIONS)})" if self.assembler.needs_detections else ""))

    def _stale_cause(self, ready: StepReady) -> str:
        """Why ``ready``'s frame does not fit its step, with the stamps compared (a warning)."""
        assembler, frame_ns, missing_ns = self.assembler, ready.frame.stamp_ns, ready.missing_ns
        used = f"planned from the newest frame, at {_seconds(frame_ns)}"
        if ready.cause == NO_DETECTIONS:
            detections_ns = assembler.newest_detections_ns
            seen = ("No detections since the instruction" if detections_ns is None else
                    f"The newest detections are at {_seconds(detections_ns)}, stamps off by "
                    f"{(detections_ns - missing_ns) / 1e9:+.3f} s")
            boxes = " without boxes" if ready.frame.detections is None else ""
            return (f"frame at {_seconds(missing_ns)} has no detections within sync_slop_s={self._slop_s()} s; "
                    f"is the detector running on {self.resolve(DETECTIONS)}? {seen}; {used}{boxes} "
                    "(detections_required:=false plans from frames alone at once)")
        report = "" if missing_ns is None else f" stamped at or after the executed report ({_seconds(missing_ns)})"
        return (f"no new frame{report} within frame_timeout_s={assembler.frame_timeout_ns / 1e9} s; {used} "
                f"(is the camera publishing on {self.resolve(CAMERA)}, with stamps on the robot's clock?)")

    def _warn(self, key: str, text: str, now_ns: int, level: str = "warning") -> None:
        """Log at most once per 5 s for each key.

        Throttled here rather than with rclpy's ``throttle_duration_sec``: rclpy inspects the caller's
        source for every call, throttled or not (benchmarks/README.md), too slow for a hot path.
        """
        last = self._last_warning_ns.get(key)
        if last is None or now_ns - last >= WARN_THROTTLE_NS:
            self._last_warning_ns[key] = now_ns
            getattr(self.logger, level)(text)

    def _withdrawn(self, step: int, now_ns: int) -> None:
        """Count a step whose frame the frame check withdrew; warn (throttled) while most of the window's were."""
        self.frames_withdrawn += 1
        self._note("frames_withdrawn", "", now_ns)
        counts = self._window_counts(now_ns)
        withdrawn, steps = counts["frames_withdrawn", ""], counts["steps_planned", ""]
        if _mostly_withdrawn(withdrawn, steps):
            self._warn("frames withdrawn", f"step {step}: the camera frame does not show what its detections say, "
                       f"as in {withdrawn} of the {steps} steps in the last {HEALTH_WINDOW_S} s: planned as with no "
                       "frame, from the detections and the sub-goal history (counted in /diagnostics "
                       "frames_withdrawn). A camera unlike the training frames? checkpoint:=hapfi-boxes plans from "
                       "the detections and reads no pixels", now_ns)

    def _plan_all(self, ready: list[StepReady], now_ns: int) -> list[dict[str, Any]]:
        """Plan each answered step; a step that fails is counted and logged, never stops the planner."""
        replies = []
        for item in ready:
            try:
                replies += self._plan(item, now_ns)
            except Exception as error:  # noqa: BLE001 - a bad step must not stop the planner
                self.inputs_rejected += 1
                self._note("inputs_rejected", "step failed", now_ns)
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
            self._note("stale_frame_steps", ready.cause, now_ns)
            self._warn(ready.cause, f"step {ready.step}: {self._stale_cause(ready)} (counted in /diagnostics "
                       "stale_frame_steps)", now_ns)
        self.steps_planned += 1
        self._note("steps_planned", "", now_ns)
        if prediction.frame_withdrawn:
            reply["frame_withdrawn"] = True
            self._withdrawn(ready.step, now_ns)
        self.latencies_ms.append(latency_ms)
        self.last_planned = PlannedStep(frame, reply)
        replies = [reply]
        if self.trigger == "frame":
            self.planner.executed(prediction.subgoal)
            # The newest buffered frame may answer the next step at once; otherwise the next frame will.
            replies += self._plan_all(self.assembler.request_next(None, finished_ns), finished_ns)
        return replies
