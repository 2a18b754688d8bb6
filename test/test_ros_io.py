"""Image conversion from message buffers, bounded JSON parsing, vision_msgs detections as plain values and
stamps (no ROS graph, no vision_msgs needed)."""

from __future__ import annotations

import array
import json
from types import SimpleNamespace

import numpy as np
import pytest

from hapfi_ros.errors import InvalidInput
from hapfi_ros.ros_io import (
    MAX_DETECTIONS,
    ExecutedReport,
    detections_from_vision,
    detections_from_vision_msg,
    ns_to_stamp,
    parse_detections,
    parse_episode,
    parse_executed,
    parse_instruction,
    parse_label_map,
    rgb_from_image,
    rgb_from_image_msg,
    stamp_from_json,
)
from hapfi_ros.subgoal import SubGoal

RNG = np.random.default_rng(0)


def padded_rows(pixels: np.ndarray, pad: int) -> bytes:
    """Rows of ``pixels`` (H, W, C) with ``pad`` junk bytes after each, as a camera driver may send."""
    height = pixels.shape[0]
    rows = pixels.reshape(height, -1)
    junk = np.full((height, pad), 77, dtype=np.uint8)
    return np.concatenate([rows, junk], axis=1).tobytes()


def test_rgb8_is_a_view_of_the_buffer_and_honours_step():
    pixels = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    data = padded_rows(pixels, pad=3)
    rgb = rgb_from_image("rgb8", 5, 7, 7 * 3 + 3, data)
    assert rgb.shape == (5, 7, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb, pixels)


def test_bgr8_and_mono8_become_rgb():
    pixels = RNG.integers(0, 256, (4, 6, 3), dtype=np.uint8)
    bgr = array.array("B", pixels[..., ::-1].tobytes())
    np.testing.assert_array_equal(rgb_from_image("bgr8", 4, 6, 18, bgr), pixels)
    gray = RNG.integers(0, 256, (4, 6), dtype=np.uint8)
    rgb = rgb_from_image("mono8", 4, 6, 8, padded_rows(gray[..., None], pad=2))
    assert rgb.shape == (4, 6, 3)
    for channel in range(3):
        np.testing.assert_array_equal(rgb[..., channel], gray)


def test_sensor_msgs_image_message_converts():
    from sensor_msgs.msg import Image

    pixels = RNG.integers(0, 256, (3, 2, 3), dtype=np.uint8)
    msg = Image(height=3, width=2, encoding="rgb8", step=6, data=pixels.tobytes())
    np.testing.assert_array_equal(rgb_from_image_msg(msg), pixels)


@pytest.mark.parametrize("encoding, height, width, step, size, message", [
    ("rgba8", 2, 2, 8, 16, "encoding"),
    ("rgb8", 0, 2, 6, 0, "out of range"),
    ("rgb8", 2, 2, 5, 12, "smaller than"),
    ("rgb8", 2, 2, 6, 11, "12 expected"),
    ("mono8", 100000, 1, 1, 100000, "out of range"),
])
def test_bad_image_sizes_are_rejected(encoding, height, width, step, size, message):
    with pytest.raises(InvalidInput, match=message):
        rgb_from_image(encoding, height, width, step, bytes(size))


def detections_text(**overrides) -> str:
    data = {"stamp": {"sec": 3, "nanosec": 500}, "frame_id": "camera", "width": 300, "height": 200,
            "detections": [{"label": "Apple", "score": 0.9, "bbox": [1, 2, 30, 40]}]}
    data.update(overrides)
    return json.dumps(data)


def test_detections_parse():
    detections = parse_detections(detections_text())
    assert detections.stamp_ns == 3_000_000_500
    assert (detections.width, detections.height, detections.frame_id) == (300, 200, "camera")
    assert detections.as_list() == [{"label": "Apple", "score": 0.9, "bbox": [1.0, 2.0, 30.0, 40.0]}]
    named = parse_detections(detections_text(detections=[{"label": "tv", "bbox": [1, 2, 3, 4]}]), {"tv": "Television"})
    assert named.boxes[0]["label"] == "Television"  # a detector's own names, through label_map


@pytest.mark.parametrize("text, message", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "JSON object"),
    (detections_text(stamp={"sec": -1}), "non-negative"),
    (detections_text(stamp={"sec": 1, "nanosec": 2_000_000_000}), "below 1e9"),
    (detections_text(width=0), "width"),
    (detections_text(height="200"), "height"),
    (detections_text(detections={"label": "Apple"}), "must be a list"),
    (detections_text(detections=[{"label": "", "bbox": [0, 0, 1, 1]}]), "label"),
    (detections_text(detections=[{"label": "Apple", "bbox": [0, 0, 1]}]), "bbox"),
    (detections_text(detections=[{"label": "Apple", "bbox": [5, 0, 1, 1]}]), "x_max < x_min"),
    (detections_text(detections=[{"label": "Apple", "score": "high", "bbox": [0, 0, 1, 1]}]), "finite"),
    (detections_text(detections=[{"label": "A", "bbox": [0, 0, 1, 1]}] * (MAX_DETECTIONS + 1)), "at most"),
    ("[" * 100000 + "]" * 100000, "not valid JSON"),
])
def test_bad_detections_are_rejected(text, message):
    with pytest.raises(InvalidInput, match=message):
        parse_detections(text)


def test_vision_msgs_detections_take_the_best_hypothesis_and_the_box_from_center_and_size():
    detections = detections_from_vision(7, "camera", [
        ([("Bowl", 0.2), ("Apple", 0.9), ("Cup", 0.9)], (20.0, 30.0, 10.0, 4.0)),  # a tie keeps the first
        ([("41", 0.5)], (5.0, 5.0, 0.0, 0.0)),  # a numeric id through the label map
        ([("Unicorn", 1.0)], (1.0, 1.0, 2.0, 2.0)),  # not in the vocabulary: kept, the model ignores it
    ], {"41": "Cup"})
    assert (detections.stamp_ns, detections.width, detections.height) == (7, None, None)  # the image's size
    assert detections.as_list() == [{"label": "Apple", "score": 0.9, "bbox": [15.0, 28.0, 25.0, 32.0]},
                                    {"label": "Cup", "score": 0.5, "bbox": [5.0, 5.0, 5.0, 5.0]},
                                    {"label": "Unicorn", "score": 1.0, "bbox": [0.0, 0.0, 2.0, 2.0]}]


def vision_message(class_id="Apple", score=0.8, box=(10.0, 20.0, 4.0, 6.0)) -> SimpleNamespace:
    """A stand-in for a vision_msgs/Detection2DArray with one detection (the same attributes)."""
    center_x, center_y, size_x, size_y = box
    result = SimpleNamespace(hypothesis=SimpleNamespace(class_id=class_id, score=score))
    bbox = SimpleNamespace(center=SimpleNamespace(position=SimpleNamespace(x=center_x, y=center_y)),
                           size_x=size_x, size_y=size_y)
    header = SimpleNamespace(stamp=SimpleNamespace(sec=2, nanosec=5), frame_id="camera")
    return SimpleNamespace(header=header, detections=[SimpleNamespace(results=[result], bbox=bbox)])


def test_vision_msgs_message_fields_are_read_as_plain_values():
    detections = detections_from_vision_msg(vision_message(), {})
    assert (detections.stamp_ns, detections.frame_id) == (2_000_000_005, "camera")
    assert detections.as_list() == [{"label": "Apple", "score": 0.8, "bbox": [8.0, 17.0, 12.0, 23.0]}]


@pytest.mark.parametrize("message, error", [
    (vision_message(score=float("nan")), "score must be a finite number"),
    (vision_message(box=(1.0, 1.0, -2.0, 1.0)), "is negative"),
    (vision_message(box=(float("inf"), 1.0, 2.0, 1.0)), "bbox must be a finite number"),
    (vision_message(class_id=""), "class_id must be a non-empty string"),
])
def test_bad_vision_msgs_detections_are_rejected(message, error):
    with pytest.raises(InvalidInput, match=error):
        detections_from_vision_msg(message, {})


def test_empty_or_oversized_vision_msgs_detections_are_rejected():
    with pytest.raises(InvalidInput, match="no hypothesis"):
        detections_from_vision(0, "", [([], (1.0, 1.0, 1.0, 1.0))], {})
    with pytest.raises(InvalidInput, match="at most 1000"):
        detections_from_vision(0, "", [([("Apple", 1.0)], (1.0, 1.0, 1.0, 1.0))] * 1001, {})


def test_label_maps_name_vocabulary_objects():
    assert parse_label_map(["0=Apple", " 41 = cup "]) == {"0": "Apple", "41": "cup"}
    for bad in (["0:Apple"], ["=Apple"], ["3=Unicorn"]):
        with pytest.raises(InvalidInput, match="must be <class id>=<object name of the vocabulary>"):
            parse_label_map(bad)


def test_oversized_detections_are_rejected_before_parsing():
    with pytest.raises(InvalidInput, match="more than the 100 accepted"):
        parse_detections(detections_text(frame_id="x" * 200), limit=100)


def test_executed_report_round_trip():
    subgoal = SubGoal("PutObject", "Apple", "Fridge")
    text = subgoal.to_json(success=False, stamp=ns_to_stamp(7_000_000_123), episode="trial_T1:0", step=2)
    report = parse_executed(text)
    assert report == ExecutedReport(subgoal, False, 7_000_000_123, step=2)
    assert parse_executed(subgoal.to_json(stamp=ns_to_stamp(1))).step is None  # the step is optional
    refused = parse_executed(subgoal.to_json(success=False, stamp=ns_to_stamp(1), reason="inside_closed"))
    assert refused.refused and not report.refused  # success false with a reason: not started
    assert not parse_executed(subgoal.to_json(success=True, stamp=ns_to_stamp(1), reason="not_here")).refused


@pytest.mark.parametrize("data, message", [
    ({"action": "Fly", "stamp": {"sec": 1, "nanosec": 0}}, "unknown action"),
    ({"action": "Stop", "success": "yes", "stamp": {"sec": 1, "nanosec": 0}}, "true or false"),
    ({"action": "Stop"}, "stamp"),
    ({"action": "Stop", "stamp": {"sec": 1}, "step": -1}, "step must be a non-negative integer"),
    ({"action": "Stop", "stamp": {"sec": 1}, "step": "3"}, "step must be"),
    ({"action": "Stop", "stamp": {"sec": 1}, "step": True}, "step must be"),
    ({"action": "Stop", "stamp": {"sec": 1}, "step": 2.0}, "step must be"),
    ({"action": "Stop", "stamp": {"sec": 1}, "success": False, "reason": 3}, "reason must be a string"),
])
def test_bad_executed_reports_are_rejected(data, message):
    with pytest.raises(InvalidInput, match=message):
        parse_executed(json.dumps(data))


def test_stamps_round_trip():
    assert stamp_from_json(ns_to_stamp(12_345_678_901)) == 12_345_678_901
    assert ns_to_stamp(1_000_000_001) == {"sec": 1, "nanosec": 1}
    with pytest.raises(InvalidInput):
        stamp_from_json({"sec": True, "nanosec": 0})


def test_instruction_and_episode_messages():
    assert parse_instruction("  Put an apple in the fridge. \n").goal == "Put an apple in the fridge."
    for bad in ("   ", "x" * 20000):
        with pytest.raises(InvalidInput):
            parse_instruction(bad)
    assert parse_episode('{"episode": "trial_T1:0", "steps": 3}')["episode"] == "trial_T1:0"
    with pytest.raises(InvalidInput, match="episode"):
        parse_episode('{"steps": 3}')
