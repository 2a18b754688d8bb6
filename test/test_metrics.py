"""The shared metric on hand-made records: pooled percentages, plan exact, step kinds, recovery."""

from __future__ import annotations

import pytest

from hapfi_ros.errors import InvalidInput
from hapfi_ros.evaluation.metrics import Scorer, StepRecord, evaluate_planner, format_table, step_kind
from hapfi_ros.subgoal import SubGoal

NAV_APPLE = SubGoal("Navigate", "Apple")
PICK_APPLE = SubGoal("PickupObject", "Apple")
NAV_FRIDGE = SubGoal("Navigate", "Fridge")
PUT_FRIDGE = SubGoal("PutObject", "Apple", "Fridge")
STOP = SubGoal("Stop")
EXPERT = [NAV_APPLE, PICK_APPLE, NAV_FRIDGE, PUT_FRIDGE, STOP]


def test_step_kinds() -> None:
    assert [step_kind(EXPERT, index) for index in range(5)] == [
        "first_navigate", "interaction", "later_navigate", "interaction", "stop"]
    assert step_kind([PICK_APPLE, NAV_FRIDGE], 1) == "first_navigate"


def test_pooled_percentages_and_plan_exact() -> None:
    scorer = Scorer()
    scorer.add_episode("a:0", "pick_and_place_simple", EXPERT, EXPERT)
    wrong = [NAV_APPLE, PICK_APPLE, SubGoal("Navigate", "CounterTop"),
             SubGoal("PutObject", "Apple", "CounterTop"), STOP]
    scorer.add_episode("b:0", "pick_cool_then_place_in_recep", wrong, EXPERT)
    short_expert = [NAV_APPLE, STOP]
    scorer.add_episode("c:0", "pick_and_place_simple", [SubGoal("PickupObject", "Apple"), STOP], short_expert)
    summary = scorer.summary("valid_seen")
    # 12 steps; wrong: c's first action, b's Navigate object, b's Put receptacle.
    assert summary["steps"] == 12 and summary["episodes"] == 3
    assert summary["actions"] == round(100 * 11 / 12, 2)
    assert summary["objects"] == round(100 * 11 / 12, 2)      # only b's Navigate CounterTop
    assert summary["receptacles"] == round(100 * 11 / 12, 2)  # only b's Put receptacle
    assert summary["total"] == round(100 * 9 / 12, 2)
    assert summary["plan_exact"] == round(100 / 3, 2)
    simple = summary["per_task_type"]["pick_and_place_simple"]
    assert simple["steps"] == 7 and simple["episodes"] == 2 and simple["plan_exact"] == 50.0
    assert simple["total"] == round(100 * 6 / 7, 2)
    kinds = summary["per_step_kind"]
    assert kinds["first_navigate"] == {"steps": 3, "errors": 1, "total": round(200 / 3, 2)}
    assert kinds["later_navigate"] == {"steps": 2, "errors": 1, "total": 50.0}
    assert kinds["interaction"] == {"steps": 4, "errors": 1, "total": 75.0}
    assert kinds["stop"] == {"steps": 3, "errors": 0, "total": 100.0}
    assert kinds["recovery"] == {"steps": 0, "errors": 0, "total": 0.0}
    assert "recovery_steps" not in summary


def test_records_added_out_of_order_get_their_kind_from_the_episode() -> None:
    scorer = Scorer()
    for index in (2, 0, 4, 1, 3):
        scorer.add(StepRecord("a:0", index, "pick_and_place_simple", EXPERT[index], EXPERT[index]))
    assert [record.kind for record in scorer.records] == [
        "first_navigate", "interaction", "later_navigate", "interaction", "stop"]
    assert scorer.summary("x")["per_step_kind"]["later_navigate"]["steps"] == 1


def test_recovery_scores() -> None:
    scorer = Scorer()
    predicted = [NAV_APPLE, PICK_APPLE, NAV_APPLE, PUT_FRIDGE, STOP]
    scorer.add_episode("a:0", "pick_and_place_simple", predicted, EXPERT, recovery=[False, False, True, True, False])
    summary = scorer.summary("synthetic")
    assert summary["recovery_steps"] == 2
    assert summary["recovery_total"] == 50.0
    assert summary["recovery_actions"] == 100.0 and summary["recovery_objects"] == 50.0
    assert summary["recovery_receptacles"] == 100.0
    assert summary["per_step_kind"]["recovery"] == {"steps": 2, "errors": 1, "total": 50.0}
    assert "Recovery Total" in format_table([("x", summary)])


def test_duplicates_and_length_mismatch_are_errors() -> None:
    scorer = Scorer()
    scorer.add(StepRecord("a:0", 0, "t", STOP, STOP))
    with pytest.raises(InvalidInput, match="scored twice"):
        scorer.add(StepRecord("a:0", 0, "t", STOP, STOP))
    with pytest.raises(InvalidInput, match="2 predictions for 5 steps"):
        scorer.add_episode("b:0", "t", [STOP, STOP], EXPERT)


def test_format_table_and_plot(tmp_path) -> None:
    scorer = Scorer()
    scorer.add_episode("a:0", "pick_and_place_simple", [NAV_APPLE, PICK_APPLE, NAV_APPLE, STOP, STOP], EXPERT)
    summary = scorer.summary("valid_seen")
    table = format_table([("oracle-template", summary), ("film", scorer.summary("valid_seen"))])
    lines = table.splitlines()
    assert lines[0].split(" | ")[0].strip() == "Planner" and "Recovery" not in table
    assert lines[2].startswith("oracle-template") and "60.00" in lines[2] and "0.00" in lines[2]
    plot = tmp_path / "confusion.png"
    scorer.confusion_plot(plot)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_planner_uses_the_planner_per_episode() -> None:
    from hapfi_ros.alfred.trajectories import Episode, Step

    steps = tuple(Step(subgoal, 0, 0, "CounterTop") for subgoal in EXPERT)
    episode = Episode("t:0", "t", "pick_and_place_simple", "valid_seen", 0, "put an apple in the fridge", "FloorPlan1",
                      "object", steps)

    class AlwaysStop:
        def predict_episode(self, episode: Episode) -> list[SubGoal]:
            return [STOP] * len(episode.steps)

    summary = evaluate_planner(AlwaysStop(), [episode], progress=False).summary("valid_seen")
    assert summary["actions"] == 20.0 and summary["per_step_kind"]["stop"]["errors"] == 0


def test_top_confusions_count_each_wrong_field_most_frequent_first() -> None:
    scorer = Scorer()
    expert = [SubGoal("Navigate", "Fridge"), SubGoal("PickupObject", "Apple"), SubGoal("PickupObject", "Apple"),
              SubGoal("Stop")]
    predicted = [SubGoal("Navigate", "Microwave"), SubGoal("PickupObject", "Tomato"), SubGoal("Navigate", "Tomato"),
                 SubGoal("Stop")]
    scorer.add_episode("e", "pick_and_place_simple", predicted, expert)
    confusions = scorer.summary("s")["top_confusions"]
    assert confusions["objects"] == [["Apple", "Tomato", 2], ["Fridge", "Microwave", 1]]
    assert confusions["actions"] == [["PickupObject", "Navigate", 1]]
    assert confusions["receptacles"] == []
