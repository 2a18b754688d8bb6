"""Issue 7, without ROS: every parser and the step assembler accept valid input or raise InvalidInput.

Hypothesis drives :mod:`hapfi_ros.ros_io` and :class:`~hapfi_ros.step_assembler.StepAssembler` with
arbitrary input; the explicit bad-input cases of the issue that test_ros_io.py and
test_step_assembler.py do not already cover follow (NaN literals, megabytes at the default limit,
missing fields, boxes outside the image, unknown labels, non-ASCII and oversized instructions,
out-of-order frames, duplicate executed reports).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.inputs import box_mask
from hapfi_ros.ros_io import (
    ENCODINGS,
    MAX_DETECTIONS_BYTES,
    MAX_INSTRUCTION_BYTES,
    Detections,
    detections_from_vision,
    parse_detections,
    parse_episode,
    parse_executed,
    parse_instruction,
    rgb_from_image,
    stamp_from_json,
)
from hapfi_ros.step_assembler import StepAssembler
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import ACTIONS, OBJECTS, class_id_of_label

PROPERTY = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
MS = 1_000_000

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**40, 2**40) | st.floats(allow_nan=True) | st.text(max_size=12),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12)
stamps = st.fixed_dictionaries({"sec": st.integers(-2, 2**33), "nanosec": st.integers(-2, 2 * 10**9)}) | json_values
numbers = st.integers(-10**6, 10**6) | st.floats(allow_nan=True, allow_infinity=True) | json_values
boxes = st.fixed_dictionaries(
    {"label": st.sampled_from(["Apple", "apple", "Unicorn", "", "empty"]) | json_values,
     "bbox": st.lists(numbers, min_size=3, max_size=5) | json_values},
    optional={"score": numbers})
detection_messages = st.fixed_dictionaries(
    {"stamp": stamps, "width": st.integers(-1, 10_000) | json_values, "height": st.integers(-1, 10_000) | json_values,
     "detections": st.lists(boxes, max_size=4) | json_values},
    optional={"frame_id": st.text(max_size=8) | json_values})
names = st.sampled_from([*ACTIONS[:4], *OBJECTS[:4], "Fly", "Unicorn", ""]) | json_values
reports = st.fixed_dictionaries({"action": names, "stamp": stamps},
                                optional={"object": names, "receptacle": names, "success": json_values})


def serialized(strategy):
    """JSON texts of ``strategy`` (with NaN/Infinity literals, as Python writes them) or arbitrary text."""
    return strategy.map(json.dumps) | st.text(max_size=200)


@PROPERTY
@given(serialized(detection_messages))
def test_parse_detections_accepts_or_raises_invalid_input(text):
    try:
        detections = parse_detections(text)
    except InvalidInput:
        return
    assert 0 < detections.width and 0 < detections.height and detections.stamp_ns >= 0
    for box in detections.boxes:
        x0, y0, x1, y1 = box["bbox"]
        assert all(map(math.isfinite, (*box["bbox"], box["score"]))) and x1 >= x0 and y1 >= y0
        assert isinstance(box["label"], str) and box["label"]
    mask = box_mask(detections.as_list(), detections.width, detections.height, 14)
    assert mask.shape == (14, 14) and int(mask.min()) >= 0  # what the parser accepts, the model can draw


@PROPERTY
@given(st.lists(st.tuples(st.lists(st.tuples(st.sampled_from(["Apple", "7", "", "Unicorn"]) | json_values, numbers),
                                   max_size=3),
                          st.tuples(numbers, numbers, numbers, numbers)), max_size=4),
       st.dictionaries(st.sampled_from(["7", "8"]), st.sampled_from(["Apple", "Bowl"])))
def test_vision_msgs_detections_accept_or_raise_invalid_input(detections, label_map):
    try:
        parsed = detections_from_vision(0, "camera", detections, label_map)
    except InvalidInput:
        return
    for box in parsed.boxes:
        x_min, y_min, x_max, y_max = box["bbox"]
        assert isinstance(box["label"], str) and box["label"] and x_min <= x_max and y_min <= y_max


@PROPERTY
@given(serialized(reports))
def test_parse_executed_accepts_or_raises_invalid_input(text):
    try:
        report = parse_executed(text)
    except InvalidInput:
        return
    assert report.subgoal.action in ACTIONS and isinstance(report.success, bool) and report.stamp_ns >= 0


@PROPERTY
@given(st.text(max_size=300)
       | st.text(min_size=MAX_INSTRUCTION_BYTES // 4 - 2, max_size=MAX_INSTRUCTION_BYTES // 4 + 2))
def test_parse_instruction_accepts_or_raises_invalid_input(text):
    try:
        instruction = parse_instruction(text)
    except InvalidInput:
        assert not text.strip() or len(text.encode()) > MAX_INSTRUCTION_BYTES or text.strip().startswith("{")
        return
    if text.strip().startswith("{"):  # the JSON form
        assert instruction.goal and all(isinstance(step, str) and step for step in instruction.steps)
        return
    assert instruction.goal == text.strip() and not instruction.steps and len(text.encode()) <= MAX_INSTRUCTION_BYTES


@PROPERTY
@given(serialized(json_values | st.fixed_dictionaries({"episode": json_values})), json_values)
def test_parse_episode_and_stamps_accept_or_raise_invalid_input(text, stamp):
    try:
        assert isinstance(parse_episode(text)["episode"], str)
    except InvalidInput:
        pass
    try:
        assert stamp_from_json(stamp) >= 0
    except InvalidInput:
        pass


@PROPERTY
@given(st.sampled_from([*ENCODINGS, "rgba8", "16UC1", ""]), st.integers(-2, 40), st.integers(-2, 40),
       st.integers(-5, 200), st.binary(max_size=2000))
def test_rgb_from_image_accepts_or_raises_invalid_input(encoding, height, width, step, data):
    try:
        rgb = rgb_from_image(encoding, height, width, step, data)
    except InvalidInput:
        return
    assert rgb.shape == (height, width, 3) and rgb.dtype == np.uint8


operations = st.lists(st.one_of(
    st.tuples(st.just("reset")),
    st.tuples(st.just("image"), st.integers(0, 60)),
    st.tuples(st.just("detections"), st.integers(0, 60)),
    st.tuples(st.just("report"), st.integers(0, 60) | st.none()),
    st.tuples(st.just("poll"), st.integers(0, 5)),
), max_size=60)


@PROPERTY
@given(operations, st.booleans(), st.booleans())
def test_step_assembler_answers_each_step_once_from_frames_of_its_episode(ops, needs_detections, pick_newest):
    """Any order of messages: InvalidInput or answers; each step once, in order, never from an older episode."""
    assembler = StepAssembler(20 * MS, 1000 * MS, needs_detections=needs_detections, pick_newest=pick_newest,
                              buffer_size=3)
    now, episode = 0, -1
    answered: set[tuple[int, int]] = set()
    newest_image: int | None = None
    for op in ops:
        now += 100 * MS
        try:
            if op[0] == "reset":
                episode, newest_image = episode + 1, None
                ready = assembler.reset(now)
            elif op[0] == "image":
                stamp = op[1] * 50 * MS
                in_order = newest_image is None or stamp >= newest_image
                ready = assembler.add_image(stamp, (episode, stamp, in_order), now)
                newest_image = stamp if in_order else newest_image
            elif op[0] == "detections":
                ready = assembler.add_detections(Detections(op[1] * 50 * MS, "camera", 8, 8, ()))
            elif op[0] == "report":
                ready = assembler.request_next(None if op[1] is None else op[1] * 50 * MS, now)
            else:
                now += op[1] * 500 * MS
                ready = assembler.poll(now)
        except InvalidInput:
            assert op[0] == "report"
            continue
        for item in ready:
            assert (item.episode, item.step) not in answered and item.episode == episode
            answered.add((item.episode, item.step))
            if item.frame is not None:
                frame_episode, stamp, in_order = item.frame.rgb
                assert frame_episode == episode and stamp == item.frame.stamp_ns and in_order
        assert len(assembler.frames) <= 3
    steps = sorted(step for answered_episode, step in answered if answered_episode == episode)
    assert steps == sorted(set(steps)) and all(0 <= step <= assembler.step for step in steps)


def test_out_of_order_images_are_counted_and_never_used():
    assembler = StepAssembler(20 * MS, 2000 * MS)
    assembler.reset(0)
    for stamp in (100, 300):
        assembler.add_image(stamp * MS, stamp, 0)
        assembler.add_detections(Detections(stamp * MS, "camera", 8, 8, ()))
    assert assembler.add_image(200 * MS, 200, 0) == [] and assembler.out_of_order == 1
    assert assembler.add_detections(Detections(200 * MS, "camera", 8, 8, ())) == []
    [ready] = assembler.request_next(150 * MS, 0)  # 200 would be the first at/after the report: it is late
    assert ready.frame.stamp_ns == 300 * MS
    assembler.reset(1)  # a new instruction: older stamps (a replayed bag) are in order again
    [ready] = assembler.add_image(50 * MS, 50, 0) + assembler.add_detections(Detections(50 * MS, "camera", 8, 8, ()))
    assert ready.frame.stamp_ns == 50 * MS and assembler.out_of_order == 1


def test_duplicate_or_older_executed_reports_are_rejected_and_do_not_advance_the_step():
    assembler = StepAssembler(20 * MS, 2000 * MS, needs_image=False)
    assembler.reset(0)
    [ready] = assembler.request_next(500 * MS, 0)
    assert ready.step == 1
    for stamp in (500, 400):
        with pytest.raises(InvalidInput, match="not newer than the previous report"):
            assembler.request_next(stamp * MS, 0)
    assert assembler.step == 1
    assert [ready.step for ready in assembler.request_next(600 * MS, 0)] == [2]
    assembler.reset(0)
    assert [ready.step for ready in assembler.request_next(100 * MS, 0)] == [1]  # a new episode starts afresh


def valid_detections(**overrides) -> str:
    data = {"stamp": {"sec": 1, "nanosec": 0}, "width": 300, "height": 300,
            "detections": [{"label": "Apple", "score": 0.9, "bbox": [1, 2, 30, 40]}]}
    return json.dumps({**data, **overrides})


@pytest.mark.parametrize("text, message", [
    (valid_detections(detections=[{"label": "Apple", "score": float("nan"), "bbox": [0, 0, 1, 1]}]), "finite"),
    (valid_detections(detections=[{"label": "Apple", "bbox": [0, 0, float("inf"), 1]}]), "finite"),
    ('{"stamp": {"sec": 1}, "width": 3, "height": 3, "detections": [{"label": "A", "bbox": [NaN, 0, 1, 1]}]}',
     "finite"),
    (json.dumps({"width": 300, "height": 300, "detections": []}), "stamp"),
    (json.dumps({"stamp": {"sec": 1}, "height": 300}), "width"),
    (valid_detections(detections=[{"label": "Apple", "score": 0.5}]), "bbox"),
    (valid_detections(detections=[{"bbox": [0, 0, 1, 1]}]), "label"),
    (valid_detections(detections=["Apple"]), "must be an object"),
    (valid_detections(frame_id="x" * MAX_DETECTIONS_BYTES), "more than the"),
])
def test_more_bad_detections_are_rejected(text, message):
    with pytest.raises(InvalidInput, match=message):
        parse_detections(text)


def test_boxes_outside_the_image_and_unknown_labels_are_accepted_then_clipped_or_ignored():
    boxes = [{"label": "Unicorn", "score": 1.0, "bbox": [0, 0, 300, 300]},
             {"label": "apple", "score": 1.0, "bbox": [-500, -500, 150, 150]},
             {"label": "Fridge", "score": 1.0, "bbox": [400, 400, 900, 900]}]
    detections = parse_detections(valid_detections(detections=boxes))
    assert [class_id_of_label(box["label"]) is None for box in detections.boxes] == [True, False, False]
    mask = box_mask(detections.as_list(), 300, 300, 14)
    apple = class_id_of_label("Apple")
    assert set(np.unique(mask)) == {0, apple} and (mask[:7, :7] == apple).all() and (mask[7:, 7:] == 0).all()
    many = parse_detections(valid_detections(detections=boxes[:1] * 1000))  # thousands of boxes: at the limit
    assert len(many.boxes) == 1000


def test_instructions_non_ascii_bounded_in_bytes_and_in_tokens():
    text = "  Lege den Apfel in den Kühlschrank — 冷蔵庫に入れて 🍎 \n"
    assert parse_instruction(text).goal == text.strip()
    with pytest.raises(InvalidInput, match="longer than"):
        parse_instruction("€" * (MAX_INSTRUCTION_BYTES // 3 + 1))  # fewer characters than bytes: bytes count
    from hapfi_ros.streaming import StreamingPlanner

    from .test_model import tiny_model, tiny_tokenizer

    tokenizer = tiny_tokenizer()
    model = tiny_model("lang", tokenizer)
    planner = StreamingPlanner(model, tokenizer)
    longest = parse_instruction("put the apple in the fridge " * (MAX_INSTRUCTION_BYTES // 29)).goal
    planner.reset(longest)  # tokenization is bounded by the model's max_instruction_tokens
    assert planner._instruction[1].shape[1] <= model.config.max_instruction_tokens
    planner.reset(text)
    assert planner.step().subgoal.action in ACTIONS


@pytest.mark.parametrize("text, message", [
    ("{oops", "not valid JSON"),
    ("[]", "JSON object"),
    (json.dumps({"action": "PickupObject", "object": "Unicorn", "stamp": {"sec": 1}}), "Unicorn"),
    (json.dumps({"action": "PutObject", "object": "Apple", "receptacle": "Moon", "stamp": {"sec": 1}}), "Moon"),
    (json.dumps({"action": "PickupObject", "object": 3, "stamp": {"sec": 1}}), "must be a string"),
    ('{"action": "Stop", "stamp": {"sec": NaN}}', "non-negative integer"),
    (json.dumps({"action": "Stop", "stamp": {"sec": 1}, "pad": "x" * 20000}), "more than the"),
])
def test_more_bad_executed_reports_are_rejected(text, message):
    with pytest.raises(InvalidInput, match=message):
        parse_executed(text)


def test_a_valid_report_round_trips_through_the_parser():
    report = parse_executed(SubGoal("OpenObject", "Fridge").to_json(stamp={"sec": 2, "nanosec": 5}))
    assert report.subgoal == SubGoal("OpenObject", "Fridge") and report.stamp_ns == 2_000_000_005


def test_huge_image_headers_are_rejected_without_allocating():
    with pytest.raises(InvalidInput, match="expected"):
        rgb_from_image("rgb8", 8192, 8192, 8192 * 3, bytes(100))
    with pytest.raises(InvalidInput, match="out of range"):
        rgb_from_image("rgb8", 1, 2**31, 2**33, bytes(10))
