"""The planner's protocol without ROS or a model: a PlanningSession driven by hand with a fake planner.

What the node did in its callbacks and is now the session's: step 0 after the instruction, a stale
answer before the report joins the history, the frame-trigger loop, the reply schema, the episode id,
counting and throttled warnings, diagnostics, runtime settings.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pytest

from hapfi_ros.errors import InvalidInput
from hapfi_ros.planning_session import PlanningSession
from hapfi_ros.ros_io import Detections, ExecutedReport
from hapfi_ros.subgoal import SubGoal

MS = 1_000_000
S = 1000 * MS
RGB = np.zeros((6, 8, 3), np.uint8)
PICKUP = SubGoal("PickupObject", "Apple")
INSTRUCTION = "Put a washed apple in the fridge."


@dataclass
class Prediction:
    subgoal: SubGoal
    scores: dict[str, float]
    frame_withdrawn: bool = False


class FakePlanner:
    """Answers every step with Navigate to a fixed place; records what it was asked, in order."""

    def __init__(self) -> None:
        self.score_threshold = 0.0
        self.history: list[SubGoal] = []
        self.calls: list[tuple] = []
        self.successes: list[bool] = []
        self.reasons: list[str] = []
        self.fail_next = False
        self.withdraw = False  # answer as if the frame check withdrew the frame

    def reset(self, instruction: str, steps=()) -> None:
        self.history = []
        self.calls.append(("reset", instruction))

    def executed(self, subgoal: SubGoal, success: bool = True, reason: str = "") -> None:
        self.history.append(subgoal)
        self.successes.append(success)
        self.reasons.append(reason)
        self.calls.append(("executed", subgoal.action))

    def step(self, rgb=None, detections=None, width=None, height=None) -> Prediction:
        if self.fail_next:
            self.fail_next = False
            raise RuntimeError("model exploded")
        self.calls.append(("step", len(self.history), width, height, detections))
        return Prediction(SubGoal("Navigate", "Fridge"), {"action": 0.91234, "object": 0.5, "receptacle": 1.0},
                          self.withdraw)


class Clock:
    """A monotonic clock that moves 3 ms each time inference is timed."""

    def __init__(self) -> None:
        self.ns = 0

    def __call__(self) -> int:
        self.ns += 3 * MS
        return self.ns


def boxes(stamp_ns: int, labels: tuple[str, ...] = ("Apple",), size: tuple[int, int] | None = (80, 60)) -> Detections:
    width, height = size if size is not None else (None, None)
    return Detections(stamp_ns, "camera", width, height,
                      tuple({"label": label, "score": 0.9, "bbox": [1.0, 2.0, 3.0, 4.0]} for label in labels))


def report(stamp_ns: int, subgoal: SubGoal = PICKUP, success: bool = True, step: int | None = None,
           reason: str = "") -> ExecutedReport:
    return ExecutedReport(subgoal, success, stamp_ns, step, reason)


def session(**options) -> tuple[PlanningSession, FakePlanner]:
    planner = FakePlanner()
    settings = {"uses_vision": True, "uses_boxes": True, "frame_timeout_s": 2.0, "clock": Clock(),
                "logger": logging.getLogger("session"), "resolve": lambda topic: f"/{topic}", **options}
    return PlanningSession(planner, **settings), planner


def frame(planning: PlanningSession, stamp_ns: int, now_ns: int = 0, **options) -> list[dict]:
    return planning.on_image(stamp_ns, RGB, now_ns) + planning.on_detections(boxes(stamp_ns, **options), now_ns)


def test_step_0_comes_from_the_first_frame_after_the_instruction_with_the_reply_schema():
    planning, planner = session()
    planning.on_episode({"episode": "trial_T1:0", "instruction": INSTRUCTION})
    assert frame(planning, 1 * S) == []  # before any instruction: only buffered
    assert planning.on_instruction(INSTRUCTION, 10 * MS) == []
    [reply] = frame(planning, 2 * S, now_ns=1 * MS)
    # latency_ms from the input's arrival (1 ms) to the reply (6 ms); inference_ms 3 to 6 ms.
    assert reply == {"episode": "trial_T1:0", "step": 0, "action": "Navigate", "object": "Fridge",
                     "receptacle": "empty", "scores": {"action": 0.9123, "object": 0.5, "receptacle": 1.0},
                     "stamp": {"sec": 2, "nanosec": 0}, "latency_ms": 5.0, "inference_ms": 3.0}
    # The model got the frame's pixels and the detections with the size they were measured in.
    assert planner.calls[-1] == ("step", 0, 80, 60, [{"label": "Apple", "score": 0.9, "bbox": [1.0, 2.0, 3.0, 4.0]}])


def test_detections_without_an_image_size_are_in_pixels_of_the_paired_image():
    planning, planner = session()
    planning.on_instruction(INSTRUCTION, 0)
    frame(planning, 1 * S, size=None)  # as vision_msgs/Detection2DArray carries them
    assert planner.calls[-1][2:4] == (8, 6)


def test_a_report_asks_for_the_next_step_from_a_frame_at_or_after_it():
    planning, planner = session()
    planning.on_instruction(INSTRUCTION, 0)
    frame(planning, 1 * S)
    assert planning.on_executed(report(2 * S), 0) == []
    assert frame(planning, int(1.5 * S)) == []  # older than the report: not for step 1
    [reply] = frame(planning, 3 * S)
    assert (reply["step"], reply["stamp"]["sec"], "stale_frame" in reply) == (1, 3, False)
    assert [call[:2] for call in planner.calls] == [("reset", INSTRUCTION), ("step", 0), ("executed", "PickupObject"),
                                                   ("step", 1)]


def test_a_step_still_open_is_answered_stale_before_the_report_joins_the_history():
    planning, planner = session()
    planning.on_instruction(INSTRUCTION, 0)
    frame(planning, 1 * S)
    planning.on_executed(report(2 * S), 0)  # step 1 waits for a frame at or after 2 s...
    planning.on_image(int(2.5 * S), RGB, 0)  # ...one comes without detections: step 1 still waits
    replies = planning.on_executed(report(4 * S), 0) + frame(planning, 5 * S)
    assert [(reply["step"], reply.get("stale_frame", False)) for reply in replies] == [(1, True), (2, False)]
    # Step 1 was planned with one sub-goal in the history, step 2 with both.
    assert [call[:2] for call in planner.calls if call[0] == "step"] == [("step", 0), ("step", 1), ("step", 2)]
    assert planning.diagnostics()["stale_frame_steps"] == 1
    # The image at 2.5 s would have fitted step 1: its detections are what was missing.
    assert planning.health(0) == (True, "stale_frame_steps: 1 of 3 steps in the last 30 s "
                                        "(no detections within sync_slop_s)")


def test_no_frame_in_time_is_answered_from_the_newest_after_frame_timeout_s(caplog):
    planning, _ = session(frame_timeout_s=1.0)
    planning.on_instruction(INSTRUCTION, 0)
    frame(planning, 1 * S)
    planning.on_executed(report(9 * S), 10 * S)
    assert planning.poll(10 * S + S // 2) == []
    with caplog.at_level(logging.WARNING, "session"):
        [reply] = planning.poll(11 * S)
    assert (reply["step"], reply["stamp"]["sec"], reply["stale_frame"]) == (1, 1, True)
    assert ("step 1: no new frame stamped at or after the executed report (9.000 s) within frame_timeout_s=1.0 s; "
            "planned from the newest frame, at 1.000 s") in caplog.text
    planning.update("frame_timeout_s", 5.0)  # a runtime setting, from now on
    planning.on_executed(report(12 * S), 20 * S)
    assert planning.poll(24 * S) == [] and len(planning.poll(25 * S)) == 1


def test_reports_that_name_their_step_keep_the_robots_numbering_through_a_lost_or_repeated_report(caplog):
    planning, planner = session()
    planning.on_instruction(INSTRUCTION, 0)
    frame(planning, 1 * S)
    planning.on_executed(report(2 * S, step=0), 0)
    assert [reply["step"] for reply in frame(planning, 3 * S)] == [1]
    with caplog.at_level(logging.WARNING, "session"):
        # The reports of steps 1 and 2 are lost: the report of step 3 asks for step 4, not for step 2.
        planning.on_executed(report(8 * S, SubGoal("OpenObject", "Fridge"), step=3), 0)
        assert [reply["step"] for reply in frame(planning, 9 * S)] == [4]
        # The report of step 1 comes late (newer stamp): a repeat, ignored; nothing is planned.
        assert planning.on_executed(report(10 * S, step=1), 0) == [] and frame(planning, 11 * S) == []
    assert "a report for step 3 after step 1: 2 report(s) missed, planning step 4" in caplog.text
    assert "a report for step 1 again (step 4 is planned): ignored" in caplog.text
    assert [call[1] for call in planner.calls if call[0] == "step"] == [0, 1, 2]  # the repeat joined no history
    values = planning.diagnostics()
    assert (values["missed_reports"], values["repeated_reports"], values["step"]) == (2, 1, 4)
    assert values["inputs_rejected"] == 0
    assert planning.health(0) == (True, "missed_reports: 2 in the last 30 s; repeated_reports: 1 in the last 30 s")
    planning.on_executed(report(12 * S), 0)  # a report without a step still advances by one
    assert [reply["step"] for reply in frame(planning, 13 * S)] == [5]


def test_the_episode_id_is_given_only_while_alfred_episode_is_about_this_instruction():
    planning, _ = session()
    planning.on_instruction(INSTRUCTION, 0)
    assert "episode" not in frame(planning, 1 * S)[0]  # nothing heard of the episode yet
    planning.on_episode({"episode": "trial_T1:0", "instruction": " " + INSTRUCTION + "\n"})
    planning.on_executed(report(2 * S), 0)
    assert frame(planning, 3 * S)[0]["episode"] == "trial_T1:0"
    planning.on_episode({"episode": "trial_T2:0", "instruction": "Slice the bread."})  # the next episode's
    planning.on_executed(report(4 * S), 0)
    assert "episode" not in frame(planning, 5 * S)[0]
    planning.on_instruction("Slice the bread.", 0)
    assert [(reply["episode"], reply["step"]) for reply in frame(planning, 6 * S)] == [("trial_T2:0", 0)]
    assert planning.diagnostics()["episode"] == "trial_T2:0"


def test_trigger_frame_plans_every_new_frame_from_its_own_sub_goals(caplog):
    planning, planner = session(trigger="frame", uses_vision=False, uses_boxes=False)
    planning.on_instruction(INSTRUCTION, 0)
    replies = []
    for second in (1, 2, 2, 3):  # a duplicate frame plans nothing
        replies += planning.on_image(second * S, RGB, 0)
    assert [(reply["step"], reply["stamp"]["sec"]) for reply in replies] == [(0, 1), (1, 2), (2, 3)]
    assert [call[:2] for call in planner.calls if call[0] == "step"] == [("step", 0), ("step", 1), ("step", 2)]
    with caplog.at_level(logging.WARNING, "session"):
        assert planning.on_executed(report(4 * S), 0) == [] and planning.on_executed(report(5 * S), 1) == []
    assert caplog.text.count("ignoring hapfi/executed: trigger is 'frame'") == 1  # throttled


def test_bad_input_and_failed_steps_are_counted_and_warned_about_once_per_topic_per_5_s(caplog):
    planning, planner = session()
    with caplog.at_level(logging.WARNING, "session"):
        assert planning.on_executed(report(1 * S), 0) == []  # before any instruction
        planning.reject("detections", InvalidInput("not JSON"), 0)
        planning.reject("detections", InvalidInput("not JSON"), 1 * S)
        planning.on_instruction(INSTRUCTION, 0)
        planner.fail_next = True
        assert frame(planning, 2 * S, labels=("Apple", "Unicorn", "unicorn")) == []  # the step fails: no reply
        planning.reject("detections", InvalidInput("not JSON"), 6 * S)
    assert "rejected a message on /hapfi/executed: executed report before any instruction" in caplog.text
    assert caplog.text.count("rejected a message on /detections: not JSON") == 2
    assert "step 0 failed: model exploded" in caplog.text
    values = planning.diagnostics()
    assert (values["inputs_rejected"], values["unknown_labels"], values["steps_planned"]) == (5, 2, 0)
    assert values["latency_p50_ms"] == ""
    assert planning.health(6 * S) == (True, "inputs_rejected: 5 in the last 30 s (/hapfi/executed: 1, "
                                            "/detections: 3, step failed: 1)")


def test_a_refused_report_tells_the_planner_it_was_not_carried_out():
    planning, planner = session()
    planning.on_instruction(INSTRUCTION, 0)
    frame(planning, 1 * S)
    planning.on_executed(report(2 * S, success=False, reason="inside_closed"), 0)
    assert planner.successes == [False]


def test_diagnostics_count_steps_failed_reports_and_latency():
    planning, planner = session()
    assert planning.health(0) == (False, "0 steps planned, 0 in the last 30 s")
    planning.on_instruction(INSTRUCTION, 0)
    frame(planning, 1 * S)
    planning.on_executed(report(2 * S, success=False), 0)
    frame(planning, 3 * S)
    assert planner.successes == [True]  # a sub-goal tried that failed joins the history (its recovery follows)
    values = planning.diagnostics()
    assert {key: values[key] for key in ("steps_planned", "failed_reports", "step", "waiting_for_frame",
                                         "frames_received", "inputs_rejected")} == {
        "steps_planned": 2, "failed_reports": 1, "step": 1, "waiting_for_frame": False, "frames_received": 2,
        "inputs_rejected": 0}
    assert values["latency_p99_ms"] >= values["latency_p50_ms"] > 0
    assert planning.health(0) == (False, "2 steps planned, 2 in the last 30 s")  # a failed sub-goal is no fault


def test_runtime_settings_reach_the_planner_and_the_assembler():
    planning, planner = session()
    planning.update("score_threshold", 0.4)
    planning.update("sync_slop_s", 0.05)
    assert planner.score_threshold == 0.4 and planning.assembler.sync_slop_ns == 50 * MS
    with pytest.raises(KeyError, match="runtime setting"):
        planning.update("history_length", 3)
    with pytest.raises(InvalidInput, match="trigger"):
        session(trigger="sometimes")


def test_a_frame_without_detections_names_the_detector_and_how_far_off_the_stamps_are(caplog):
    planning, _ = session(frame_timeout_s=1.0)
    planning.on_instruction(INSTRUCTION, 0)
    with caplog.at_level(logging.WARNING, "session"):
        planning.on_image(5 * S, RGB, 0)
        planning.on_detections(boxes(1 * S), 0)  # the detector's stamps are 4 s behind the camera's
        [reply] = planning.poll(1 * S)
    assert reply["stale_frame"]
    assert ("step 0: frame at 5.000 s has no detections within sync_slop_s=0.02 s; is the detector running on "
            "/detections? The newest detections are at 1.000 s, stamps off by -4.000 s; planned from the newest "
            "frame, at 5.000 s without boxes") in caplog.text
    camera_alone, _ = session(frame_timeout_s=1.0)
    camera_alone.on_instruction(INSTRUCTION, 0)
    with caplog.at_level(logging.WARNING, "session"):
        camera_alone.on_image(5 * S, RGB, 0)
        camera_alone.poll(1 * S)
    assert "is the detector running on /detections? No detections since the instruction;" in caplog.text


def test_detections_without_a_frame_name_the_camera(caplog):
    planning, _ = session(frame_timeout_s=1.0)
    planning.on_instruction(INSTRUCTION, 0)
    with caplog.at_level(logging.WARNING, "session"):
        for stamp in range(6):  # the buffer keeps 4: two are dropped without a frame
            planning.on_detections(boxes(stamp * S), 0)
        assert planning.poll(2 * S) == []  # no frame to answer step 0 with; warned already (throttled)
        assert planning.poll(6 * S) == []
    assert caplog.text.count("have no camera frame") == 2
    assert ("dropped detections at 0.000 s have no camera frame within sync_slop_s=0.02 s (no camera frame since "
            "the instruction); is the camera publishing on /camera/image_raw?") in caplog.text
    assert "step 0 waits: detections at 5.000 s have no camera frame" in caplog.text
    assert planning.health(7 * S) == (True, "waiting_for_frame: step 0 for 7.0 s (detections without a camera "
                                            "frame); detections_dropped: 2 in the last 30 s (no camera frame "
                                            "within sync_slop_s)")


def test_unknown_labels_are_warned_about_once_each(caplog):
    planning, _ = session()
    planning.on_instruction(INSTRUCTION, 0)
    with caplog.at_level(logging.WARNING, "session"):
        for stamp in (1, 2):
            frame(planning, stamp * S, labels=("person", "Apple", "tv", "person"))
    assert caplog.text.count("detections label 'person' is not an object the model knows") == 1
    assert caplog.text.count("detections label 'tv' is not an object the model knows") == 1
    assert "label_map:=\"['tv=<object name>']\"" in caplog.text and "'Apple'" not in caplog.text
    assert planning.diagnostics()["unknown_labels"] == 6


def test_without_detections_required_a_camera_alone_is_planned_from_without_boxes(caplog):
    planning, planner = session(detections_required=False)
    planning.on_instruction(INSTRUCTION, 0)
    with caplog.at_level(logging.WARNING, "session"):
        assert planning.on_image(1 * S, RGB, 0) == [] and planning.poll(19 * MS) == []
        [reply] = planning.poll(20 * MS)  # sync_slop_s after the image came
        assert caplog.text == ""
        planning.on_detections(boxes(1 * S), 30 * MS)  # a detector slower than sync_slop_s
    assert "stale_frame" not in reply and planner.calls[-1] == ("step", 0, 8, 6, [])
    assert "came more than sync_slop_s=0.02 s after their frame" in caplog.text
    values = planning.diagnostics()
    assert (values["frames_without_detections"], values["late_detections"]) == (1, 1)
    assert planning.health(S) == (True, "late_detections: 1 in the last 30 s (after their frame was planned from "
                                        "alone)")
    planning.update("detections_required", True)
    planning.on_executed(report(2 * S), S)
    assert planning.on_image(3 * S, RGB, S) == [] and planning.poll(2 * S) == []  # waits for its detections again


def test_diagnostics_name_the_counter_behind_a_warn_and_return_to_ok():
    planning, _ = session(frame_timeout_s=1.0)
    planning.on_instruction(INSTRUCTION, 0)
    planning.on_image(1 * S, RGB, 0)
    planning.poll(1 * S)  # stale: no detections
    for step in range(1, 4):
        planning.on_executed(report(step * 10 * S), step * 10 * S)
        frame(planning, step * 10 * S + MS, step * 10 * S)
    assert planning.health(31 * S) == (True, "stale_frame_steps: 1 of 4 steps in the last 30 s "
                                             "(no detections within sync_slop_s)")
    assert planning.health(32 * S) == (False, "4 steps planned, 3 in the last 30 s")
    assert planning.diagnostics()["stale_frame_steps"] == 1  # the lifetime counter stays


def test_the_last_step_and_the_last_failed_report_are_kept_for_the_debug_image():
    planning, _ = session()
    planning.on_instruction(INSTRUCTION, 0)
    [reply] = frame(planning, 1 * S)
    assert planning.last_planned.reply is reply and planning.last_planned.frame.stamp_ns == 1 * S
    assert planning.last_failure is None
    refused = report(2 * S, success=False, reason="inside_closed")
    planning.on_executed(refused, 0)
    planning.on_executed(report(3 * S), 0)
    assert planning.last_failure is refused  # until the next failure or instruction
    planning.on_instruction(INSTRUCTION, 0)
    assert planning.last_failure is None


def test_a_withdrawn_frame_is_flagged_and_counted_and_warned_about_while_most_are(caplog):
    planning, planner = session()
    planning.on_instruction(INSTRUCTION, 0)
    planner.withdraw = True
    with caplog.at_level(logging.WARNING, "session"):
        [first] = frame(planning, 1 * S, now_ns=1 * S)
        planner.withdraw = False
        for second in range(2, 5):  # three frames kept: 1 of 4 withdrawn is the check's rare false alarm
            planning.on_executed(report(second * S), second * S)
            frame(planning, second * S, now_ns=second * S)
    assert first["frame_withdrawn"] is True and caplog.text == ""
    assert planning.diagnostics()["frames_withdrawn"] == 1
    assert planning.health(5 * S) == (False, "4 steps planned, 4 in the last 30 s")
    planner.withdraw = True
    with caplog.at_level(logging.WARNING, "session"):
        for second in range(5, 10):  # now 6 of 9 withdrawn: a camera unlike the training frames
            planning.on_executed(report(second * S), second * S)
            [reply] = frame(planning, second * S, now_ns=second * S)
            assert reply["frame_withdrawn"] is True
    assert caplog.text.count("does not show what its detections say") == 1  # throttled: once in 5 s
    assert "as in 4 of the 7 steps in the last 30 s" in caplog.text and "checkpoint:=hapfi-boxes" in caplog.text
    assert planning.diagnostics()["frames_withdrawn"] == 6
    assert planning.health(10 * S) == (True, "frames_withdrawn: 6 of 9 steps in the last 30 s (frames that do not "
                                             "show what their detections say, planned as with no frame)")
    assert planning.health(40 * S)[0] is False
