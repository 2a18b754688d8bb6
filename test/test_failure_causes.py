"""Failure causes read off closed-loop traces: real fixture episodes run through the executor with plans
changed the way planners get them wrong."""

import json

import pytest

from hapfi_ros.alfred.executor import EpisodeRun
from hapfi_ros.errors import InvalidInput
from hapfi_ros.evaluation.failure_causes import causes_table, failure_cause, main, read_traces
from hapfi_ros.subgoal import SubGoal


def trace_of(episode, subgoals, scenes) -> dict:
    run = EpisodeRun(episode, scene_objects=scenes)
    for subgoal in subgoals:
        if run.done:
            break
        run.execute(subgoal)
    return run.trace()


def swapped(subgoals, action: str, new: SubGoal) -> list[SubGoal]:
    """The plan with its first ``action`` sub-goal replaced by ``new``."""
    index = next(i for i, subgoal in enumerate(subgoals) if subgoal.action == action)
    return [*subgoals[:index], new, *subgoals[index + 1:]]


def test_each_way_of_failing_gets_its_cause(episodes_by_task, scenes) -> None:
    heat = episodes_by_task["pick_heat_then_place_in_recep"]
    plan = list(heat.subgoals)
    assert failure_cause(trace_of(heat, plan, scenes)) == ""
    with pytest.raises(InvalidInput, match="not over"):
        failure_cause(trace_of(heat, plan[:-1], scenes))  # no Stop and steps left
    assert failure_cause(trace_of(heat, [SubGoal("PickupObject", "Fridge", "empty")] * 100, scenes)) \
        == "refusal_loop"
    assert failure_cause(trace_of(heat, [SubGoal("Navigate", "Fridge", "empty"),
                                         SubGoal("Navigate", "CounterTop", "empty")] * 50, scenes)) == "step_limit"
    no_heat = [subgoal for subgoal in plan if subgoal.action != "ToggleObjectOn"]
    assert failure_cause(trace_of(heat, no_heat, scenes)) == "missing_change"
    assert failure_cause(trace_of(heat, [SubGoal("Stop", "empty", "empty")], scenes)) == "wrong_object"
    simple = episodes_by_task["pick_and_place_simple"]  # the apple into the fridge
    assert [subgoal.words() for subgoal in simple.subgoals[:2]] == ["Navigate CounterTop", "PickupObject Apple"]
    wrong_place = [*simple.subgoals[:2], SubGoal("Navigate", "DiningTable", "empty"),
                   SubGoal("PutObject", "Apple", "DiningTable"), SubGoal("Stop", "empty", "empty")]
    assert failure_cause(trace_of(simple, wrong_place, scenes)) == "wrong_receptacle"


def test_the_table_and_the_command_read_rollout_traces(episodes_by_task, scenes, tmp_path, capsys) -> None:
    simple = episodes_by_task["pick_and_place_simple"]
    traces = [trace_of(simple, simple.subgoals, scenes), trace_of(simple, [SubGoal("Stop", "empty", "empty")],
                                                                  scenes)]
    table = causes_table([("mine", traces)])
    assert table.splitlines()[2].split("|")[-2:] == ["      1 ", "        2"]
    path = tmp_path / "trace.jsonl"
    path.write_text("".join(json.dumps(trace) + "\n" for trace in traces))
    assert read_traces(path) == json.loads(json.dumps(traces))
    assert main([str(path), str(path)]) == 0
    assert "completed by trace only: 0" in capsys.readouterr().out
    path.write_text('{"not": "a trace"}\n')
    with pytest.raises(InvalidInput, match="no hapfi rollout --trace episodes"):
        read_traces(path)
