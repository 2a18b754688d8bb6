"""Why a sub-goal was refused: one vocabulary, from the executor through hapfi/executed and the closed loop."""

import pytest

from hapfi_ros.closed_loop import PlanReplay, rollout
from hapfi_ros.errors import InvalidInput
from hapfi_ros.refusals import REFUSALS, check_refusal
from hapfi_ros.ros_io import ns_to_stamp, parse_executed
from hapfi_ros.subgoal import SubGoal


def test_the_executed_parser_takes_the_vocabulary_and_rejects_other_words() -> None:
    subgoal = SubGoal("PickupObject", "Apple")
    for reason in REFUSALS:
        report = parse_executed(subgoal.to_json(success=False, stamp=ns_to_stamp(1), reason=reason))
        assert report.refused and report.reason == reason
    assert parse_executed(subgoal.to_json(success=False, stamp=ns_to_stamp(1))).reason == ""  # optional
    with pytest.raises(InvalidInput, match="unknown refusal reason 'the apple is gone'.*not_here"):
        parse_executed(subgoal.to_json(success=False, stamp=ns_to_stamp(1), reason="the apple is gone"))
    assert check_refusal("no_knife") == "no_knife"
    assert len(set(REFUSALS)) == len(REFUSALS)


class Recording(PlanReplay):
    """A fixed plan that records every report it is given."""

    def __init__(self, plan: list[SubGoal]) -> None:
        super().__init__("recording", lambda episode: plan)
        self.reports: list[tuple[str, bool, str]] = []

    def executed(self, index: int, subgoal: SubGoal, success: bool, reason: str = "") -> None:
        self.reports.append((subgoal.words(), success, reason))


def test_the_closed_loop_tells_the_planner_why(episodes_by_task, scenes) -> None:
    episode = episodes_by_task["pick_and_place_simple"]
    first = episode.subgoals[:2]  # Navigate to the object's place, PickupObject it
    plan = [SubGoal("PutObject", "Apple", "Fridge"), SubGoal("Navigate", "Toilet"), *first,
            SubGoal("Navigate", first[1].object), first[1], SubGoal("SliceObject", "Apple")]
    planner = Recording(plan)
    rollout([episode], planner, 0, 0.0, scenes, 32, progress=False)
    assert [reason for _, _, reason in planner.reports] == [
        "hand_empty", "not_in_room", "", "", "already_holding", "hand_full", "no_knife", ""]
    assert all(success == (reason == "") for _, success, reason in planner.reports)
