"""What the nodes read from and write to topics, as plain Python (no rclpy needed here).

Images are converted straight from the message buffer (``np.frombuffer`` + reshape, honouring the
row ``step``); detections and executed reports are JSON strings parsed with size limits, or detections
come as ``vision_msgs/Detection2DArray`` (read as plain values, so that no vision_msgs is needed here). Every
bad input raises :class:`~hapfi_ros.errors.InvalidInput` with a message saying what is wrong, so a node
can count it and go on.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.refusals import check_refusal
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import class_id_of_label

#: Image encodings the planner accepts and their channel counts.
ENCODINGS: dict[str, int] = {"rgb8": 3, "bgr8": 3, "mono8": 1}
#: Largest image side accepted (guards against absurd headers).
MAX_IMAGE_SIDE = 8192
#: Largest detections message accepted, in bytes of UTF-8 JSON.
MAX_DETECTIONS_BYTES = 1 << 20
#: Most boxes accepted in one detections message.
MAX_DETECTIONS = 1000
#: Largest executed report / instruction accepted, in bytes.
MAX_REPORT_BYTES = 16 << 10
MAX_INSTRUCTION_BYTES = 16 << 10
NS_PER_S = 1_000_000_000


def stamp_to_ns(sec: int, nanosec: int) -> int:
    """A ROS time (``builtin_interfaces/Time``) as integer nanoseconds."""
    return int(sec) * NS_PER_S + int(nanosec)


def ns_to_stamp(stamp_ns: int) -> dict[str, int]:
    """Integer nanoseconds as the ``{"sec", "nanosec"}`` stamp JSON of the messages."""
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    return {"sec": sec, "nanosec": nanosec}


def stamp_from_json(value: Any, what: str = "stamp") -> int:
    """Read a ``{"sec": int, "nanosec": int}`` JSON stamp as nanoseconds."""
    if not isinstance(value, dict):
        raise InvalidInput(f"{what} must be an object {{\"sec\": ..., \"nanosec\": ...}}, got {value!r:.80}")
    sec, nanosec = value.get("sec"), value.get("nanosec", 0)
    for name, number in (("sec", sec), ("nanosec", nanosec)):
        if not isinstance(number, int) or isinstance(number, bool) or number < 0:
            raise InvalidInput(f"{what}.{name} must be a non-negative integer, got {number!r:.80}")
    if nanosec >= NS_PER_S:
        raise InvalidInput(f"{what}.nanosec must be below 1e9, got {nanosec}")
    return stamp_to_ns(sec, nanosec)


def rgb_from_image(encoding: str, height: int, width: int, step: int, data: Any) -> np.ndarray:
    """An (H, W, 3) uint8 RGB view of a ``sensor_msgs/Image`` buffer (rgb8, bgr8 or mono8).

    ``data`` is the message's ``data`` field (``array.array``, ``bytes`` or ``memoryview``); rows are
    ``step`` bytes apart (padding ignored). No per-pixel Python; rgb8 is a zero-copy view.
    """
    channels = ENCODINGS.get(encoding)
    if channels is None:
        raise InvalidInput(f"image encoding {encoding!r} not accepted; publish one of {sorted(ENCODINGS)}")
    if not (0 < height <= MAX_IMAGE_SIDE and 0 < width <= MAX_IMAGE_SIDE):
        raise InvalidInput(f"image size {width}x{height} out of range (1..{MAX_IMAGE_SIDE} per side)")
    row_bytes = width * channels
    if step < row_bytes:
        raise InvalidInput(f"image step {step} is smaller than width*channels = {row_bytes}")
    buffer = np.frombuffer(data, dtype=np.uint8)
    if buffer.size < step * height:
        raise InvalidInput(f"image data holds {buffer.size} bytes, {step * height} expected "
                           f"(step {step} x height {height})")
    pixels = buffer[: step * height].reshape(height, step)[:, :row_bytes].reshape(height, width, channels)
    if encoding == "bgr8":
        return pixels[..., ::-1]
    if encoding == "mono8":
        return np.broadcast_to(pixels, (height, width, 3))
    return pixels


def rgb_from_image_msg(msg: Any) -> np.ndarray:
    """:func:`rgb_from_image` on a ``sensor_msgs/Image`` message."""
    return rgb_from_image(msg.encoding, msg.height, msg.width, msg.step, msg.data)


def _load_json(text: str, limit: int, what: str) -> dict[str, Any]:
    size = len(text.encode("utf-8"))
    if size > limit:
        raise InvalidInput(f"{what} is {size} bytes, more than the {limit} accepted")
    return read_json_object(text, what)


#: No label renamed.
NO_LABEL_MAP: Mapping[str, str] = MappingProxyType({})


@dataclass(frozen=True)
class Detections:
    """One detections message: boxes in pixel coordinates of a ``width`` x ``height`` image (None: of the
    image it pairs with, as for ``vision_msgs``, which carries no image size)."""

    stamp_ns: int
    frame_id: str
    width: int | None
    height: int | None
    boxes: tuple[dict[str, Any], ...]

    def as_list(self) -> list[dict[str, Any]]:
        """The boxes as ``[{"label", "score", "bbox"}]``, the form the model's rasterizer reads."""
        return [dict(box) for box in self.boxes]


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InvalidInput(f"{what} must be a finite number, got {value!r:.80}")
    return float(value)


def parse_detections(text: str, label_map: Mapping[str, str] = NO_LABEL_MAP,
                     limit: int = MAX_DETECTIONS_BYTES) -> Detections:
    """Parse the detections JSON (docs/design.md §3), each label through ``label_map`` when that has it (a
    detector's own names: ``{"tv": "Television"}``); labels are checked against nothing: the model maps them."""
    data = _load_json(text, limit, "detections message")
    stamp_ns = stamp_from_json(data.get("stamp"), "detections stamp")
    sizes = []
    for key in ("width", "height"):
        value = data.get(key)
        if not isinstance(value, int) or isinstance(value, bool) or not 0 < value <= MAX_IMAGE_SIDE:
            raise InvalidInput(f"detections {key} must be an integer in 1..{MAX_IMAGE_SIDE}, got {value!r:.80}")
        sizes.append(value)
    frame_id = data.get("frame_id", "")
    if not isinstance(frame_id, str):
        raise InvalidInput(f"detections frame_id must be a string, got {frame_id!r:.80}")
    items = data.get("detections", [])
    if not isinstance(items, list):
        raise InvalidInput("detections.detections must be a list of {label, score, bbox}")
    if len(items) > MAX_DETECTIONS:
        raise InvalidInput(f"{len(items)} detections in one message, at most {MAX_DETECTIONS} accepted")
    boxes = []
    for number, item in enumerate(items):
        if not isinstance(item, dict):
            raise InvalidInput(f"detection {number} must be an object {{label, score, bbox}}")
        label = item.get("label")
        if not isinstance(label, str) or not label:
            raise InvalidInput(f"detection {number}: label must be a non-empty string, got {label!r:.80}")
        score = _number(item.get("score", 1.0), f"detection {number} score")
        bbox = item.get("bbox")
        if not isinstance(bbox, list) or len(bbox) != 4:
            raise InvalidInput(f"detection {number}: bbox must be [x_min, y_min, x_max, y_max]")
        box = [_number(value, f"detection {number} bbox") for value in bbox]
        if box[2] < box[0] or box[3] < box[1]:
            raise InvalidInput(f"detection {number}: bbox {box} has x_max < x_min or y_max < y_min")
        boxes.append({"label": label_map.get(label, label), "score": score, "bbox": box})
    return Detections(stamp_ns, frame_id, sizes[0], sizes[1], tuple(boxes))


#: One ``vision_msgs/Detection2D`` as plain values: its hypotheses ``[(class_id, score)]`` and its box
#: ``(center_x, center_y, size_x, size_y)`` in pixels.
VisionDetection = tuple[Sequence[tuple[str, float]], tuple[float, float, float, float]]


def parse_label_map(entries: Sequence[str]) -> dict[str, str]:
    """The ``label_map`` parameter, ``["0=Apple", "tv=Television"]``: a detector's class ids or labels ->
    vocabulary names."""
    mapping = {}
    for entry in entries:
        class_id, equals, name = (part.strip() for part in entry.partition("="))
        if not equals or not class_id or class_id_of_label(name) is None:
            raise InvalidInput(f"entry {entry!r} must be <class id>=<object name of the vocabulary>")
        mapping[class_id] = name
    return mapping


def detections_from_vision(stamp_ns: int, frame_id: str, detections: Sequence[VisionDetection],
                           label_map: Mapping[str, str]) -> Detections:
    """A ``vision_msgs/Detection2DArray``, as plain values, in pixels of the image it pairs with.

    Each box's class is its highest-scoring hypothesis's ``class_id``, through ``label_map`` when that
    has it (detectors that publish numeric ids), else read as a vocabulary name; the box is
    ``bbox.center.position`` +- half ``size_x`` / ``size_y``. Checked as the JSON detections are.
    """
    if len(detections) > MAX_DETECTIONS:
        raise InvalidInput(f"{len(detections)} detections in one message, at most {MAX_DETECTIONS} accepted")
    boxes = []
    for number, (hypotheses, box) in enumerate(detections):
        if not hypotheses:
            raise InvalidInput(f"detection {number} has no hypothesis (results is empty)")
        scored = [(_number(score, f"detection {number} score"), class_id) for class_id, score in hypotheses]
        score, class_id = max(scored, key=lambda item: item[0])
        if not isinstance(class_id, str) or not class_id:
            raise InvalidInput(f"detection {number}: class_id must be a non-empty string, got {class_id!r:.80}")
        center_x, center_y, size_x, size_y = (_number(value, f"detection {number} bbox") for value in box)
        if size_x < 0 or size_y < 0:
            raise InvalidInput(f"detection {number}: bbox size {size_x} x {size_y} is negative")
        boxes.append({"label": label_map.get(class_id, class_id), "score": score,
                      "bbox": [center_x - size_x / 2, center_y - size_y / 2, center_x + size_x / 2,
                               center_y + size_y / 2]})
    return Detections(stamp_ns, frame_id, None, None, tuple(boxes))


def detections_from_vision_msg(msg: Any, label_map: Mapping[str, str]) -> Detections:
    """:func:`detections_from_vision` on a ``vision_msgs/Detection2DArray`` message."""
    stamp = msg.header.stamp
    return detections_from_vision(
        stamp_to_ns(stamp.sec, stamp.nanosec), msg.header.frame_id,
        [([(result.hypothesis.class_id, result.hypothesis.score) for result in detection.results],
          (detection.bbox.center.position.x, detection.bbox.center.position.y, detection.bbox.size_x,
           detection.bbox.size_y)) for detection in msg.detections], label_map)


@dataclass(frozen=True)
class ExecutedReport:
    """A ``hapfi/executed`` report: the sub-goal the robot finished, whether it thinks it worked, when, and
    (when the robot says) the number of the step it completes and why it failed (``reason``)."""

    subgoal: SubGoal
    success: bool
    stamp_ns: int
    step: int | None = None
    reason: str = ""

    @property
    def refused(self) -> bool:
        """Success false with a ``reason``: the robot did not start the sub-goal (a precondition failed,
        nothing changed); success false without one is a sub-goal tried that failed."""
        return not self.success and bool(self.reason)


def parse_executed(text: str, limit: int = MAX_REPORT_BYTES) -> ExecutedReport:
    """Parse ``{"action", "object", "receptacle", "success", "stamp"}`` and the optional ``"step"`` and ``"reason"``."""
    data = _load_json(text, limit, "executed report")
    subgoal = SubGoal.from_dict(data)
    success = data.get("success", True)
    if not isinstance(success, bool):
        raise InvalidInput(f"executed report success must be true or false, got {success!r:.80}")
    step = data.get("step")
    if step is not None and (not isinstance(step, int) or isinstance(step, bool) or step < 0):
        raise InvalidInput(f"executed report step must be a non-negative integer, got {step!r:.80}")
    reason = data.get("reason", "")
    if not isinstance(reason, str):
        raise InvalidInput(f"executed report reason must be a string, got {reason!r:.80}")
    if reason:
        check_refusal(reason)
    return ExecutedReport(subgoal, success, stamp_from_json(data.get("stamp"), "executed report stamp"), step,
                          reason)


@dataclass(frozen=True)
class Instruction:
    """An ``instruction`` message: the goal and, in its JSON form, the step-by-step instructions."""

    goal: str
    steps: tuple[str, ...] = ()


#: The keys of the instruction's JSON form.
INSTRUCTION_KEYS = ("goal", "steps")


def parse_instruction(text: str, limit: int = MAX_INSTRUCTION_BYTES) -> Instruction:
    """An ``instruction`` message: plain text is the goal alone (stripped); a text starting with ``{`` is the
    JSON form ``{"goal": "...", "steps": ["...", ...]}`` (``steps`` optional, blank steps dropped). Empty,
    oversized or malformed instructions are rejected."""
    if len(text.encode("utf-8")) > limit:
        raise InvalidInput(f"instruction longer than {limit} bytes")
    stripped = text.strip()
    if not stripped:
        raise InvalidInput("instruction is empty")
    if not stripped.startswith("{"):
        return Instruction(stripped)
    form = 'the JSON form {"goal": "...", "steps": ["...", ...]}'
    data = read_json_object(stripped, f"instruction starting with '{{' ({form})")
    unknown = sorted(set(data) - set(INSTRUCTION_KEYS))
    if unknown:
        raise InvalidInput(f"instruction JSON has unknown key(s) {', '.join(map(repr, unknown)):.80}; {form}")
    goal, steps = data.get("goal"), data.get("steps", [])
    if not isinstance(goal, str) or not goal.strip():
        raise InvalidInput(f"instruction JSON: goal must be a non-empty string, got {goal!r:.80}")
    if not isinstance(steps, list) or not all(isinstance(step, str) for step in steps):
        raise InvalidInput(f"instruction JSON: steps must be a list of strings, got {steps!r:.80}")
    return Instruction(goal.strip(), tuple(step.strip() for step in steps if step.strip()))


def instruction_message(goal: str, steps: Sequence[str] = ()) -> str:
    """The ``instruction`` message of a goal and its step-by-step instructions: plain text without steps, else
    the JSON form (what :func:`parse_instruction` reads back; also for a goal that starts with ``{``)."""
    if not steps and not goal.lstrip().startswith("{"):
        return goal
    return json.dumps({"goal": goal, "steps": list(steps)}, ensure_ascii=False)


def parse_episode(text: str, limit: int = MAX_REPORT_BYTES) -> dict[str, Any]:
    """The ``alfred/episode`` JSON: an object with a string ``episode`` id."""
    data = _load_json(text, limit, "episode message")
    if not isinstance(data.get("episode"), str):
        raise InvalidInput("episode message must be a JSON object with a string \"episode\" id")
    return data
