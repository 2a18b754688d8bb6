"""The planner's parameters without a running node: descriptors, and what the on-set callback refuses when."""

from __future__ import annotations

import json
import sys

import pytest
from rcl_interfaces.msg import ParameterType
from rclpy.parameter import Parameter

from hapfi_ros.nodes.planner_config import BY_NAME, PARAMETERS, RUNTIME, check, detections_input, load_planner
from hapfi_ros.planning_session import RUNTIME_SETTINGS

UNCONFIGURED, INACTIVE, ACTIVE = (False, False), (True, False), (True, True)


def refused(name: str, value, state: tuple[bool, bool]) -> str:
    """The reason ``name := value`` is refused in ``state`` ('' when it is accepted)."""
    result = check([Parameter(name, value=value)], *state)
    assert result.successful == (result.reason == "")
    return result.reason


def test_descriptors_state_ranges_choices_and_when_each_parameter_is_read():
    timeout = BY_NAME["frame_timeout_s"].descriptor()
    assert (timeout.floating_point_range[0].from_value, timeout.floating_point_range[0].to_value) == (0.001, 3600.0)
    assert timeout.additional_constraints == "applied at once, in any state"
    history = BY_NAME["history_length"].descriptor()
    assert (history.integer_range[0].from_value, history.integer_range[0].step) == (0, 1)
    assert not history.floating_point_range
    trigger = BY_NAME["trigger"].descriptor()
    assert trigger.additional_constraints == "read by configure: set it while unconfigured; one of: executed, frame"
    assert BY_NAME["autostart"].descriptor().read_only and not trigger.read_only
    assert {parameter.name for parameter in PARAMETERS if parameter.read == RUNTIME} == set(RUNTIME_SETTINGS)
    for parameter in PARAMETERS:  # every default is of a ROS parameter type and within its own limits
        if parameter.name == "label_map":  # none: a string array only when set
            assert parameter.default == Parameter.Type.STRING_ARRAY
            continue
        assert Parameter(parameter.name, value=parameter.default).type_ != ParameterType.PARAMETER_NOT_SET
        assert check([Parameter(parameter.name, value=parameter.default)], *UNCONFIGURED).successful


@pytest.mark.parametrize("name, value", [("checkpoint", "/models/other"), ("device", "cuda"), ("history_length", 3),
                                         ("threads", 2), ("engine", "onnxruntime")])
def test_what_configure_reads_is_settable_only_while_unconfigured(name, value):
    assert refused(name, value, UNCONFIGURED) == ""
    for state in (INACTIVE, ACTIVE):
        assert refused(name, value, state).startswith(f"{name} is read by configure and the planner is configured: "
                                                      "deactivate, cleanup, set it, configure")


def test_configure_runs_inference_on_the_threads_asked_for_and_zero_leaves_torch_its_default():
    import torch

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        load_planner("", "cpu", 0, 0.0, threads=0)
        assert torch.get_num_threads() == 2
        load_planner("", "cpu", 0, 0.0, threads=1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_what_activate_reads_is_settable_while_not_active_and_runtime_parameters_always():
    assert refused("image_reliability", "reliable", INACTIVE) == ""
    assert "is read by activate and the planner is active" in refused("image_reliability", "reliable", ACTIVE)
    for state in (UNCONFIGURED, INACTIVE, ACTIVE):
        assert refused("score_threshold", 0.3, state) == refused("frame_timeout_s", 0.5, state) == ""
    assert refused("use_sim_time", True, ACTIVE) == ""  # rclpy's own


def test_values_outside_the_choices_are_refused_with_the_choices():
    assert refused("trigger", "sometimes", UNCONFIGURED) == "trigger must be one of executed, frame, got 'sometimes'"
    assert "best_effort, reliable" in refused("image_reliability", "fast", INACTIVE)


def test_vision_msgs_and_label_maps_are_checked_when_set(monkeypatch):
    monkeypatch.setitem(sys.modules, "vision_msgs", None)  # as where it is not installed
    assert refused("detections_format", "vision_msgs", INACTIVE).startswith(
        "detections_format: vision_msgs is not installed here: apt install ros-jazzy-vision-msgs")
    assert refused("detections_format", "json", INACTIVE) == ""
    assert refused("label_map", ["7=Apple", "8=cup"], INACTIVE) == ""
    assert "entry '8=Unicorn' must be <class id>=<object name" in refused("label_map", ["8=Unicorn"], INACTIVE)


def test_json_detections_are_read_from_a_string_with_the_label_map():
    from std_msgs.msg import String

    values = {"detections_format": "json", "label_map": ["tv=Television"]}
    message_type, parse = detections_input(values.get)
    boxes = [{"label": label, "bbox": [0, 0, 1, 1]} for label in ("tv", "person")]
    text = json.dumps({"stamp": {"sec": 1, "nanosec": 0}, "width": 8, "height": 6, "detections": boxes})
    detections = parse(String(data=text))
    assert message_type is String and detections.width == 8
    assert [box["label"] for box in detections.boxes] == ["Television", "person"]


def test_detections_required_is_a_runtime_switch_that_defaults_to_waiting_for_detections():
    spec = BY_NAME["detections_required"]
    assert (spec.default, spec.read) == (True, RUNTIME) and "sync_slop_s" in spec.description
    assert refused("detections_required", False, ACTIVE) == ""


def test_the_camera_qos_defaults_to_reliable_with_the_reason():
    spec = BY_NAME["image_reliability"]
    assert spec.default == "reliable" and "best-effort subscription got 11 of 50" in spec.description
