"""Closed-loop rollouts: planners driving the executor, the scores, and ``hapfi rollout``."""

import json

import pytest

from hapfi_ros import cli
from hapfi_ros.alfred.executor import EpisodeRun
from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.closed_loop import CheckpointRollout, PlanReplay, make_closed_loop_planner, rollout
from hapfi_ros.errors import InvalidInput
from hapfi_ros.evaluation.outcomes import summarize
from hapfi_ros.paths import find_shipped_model
from hapfi_ros.streaming import StreamingPlanner
from hapfi_ros.subgoal import SubGoal

from .conftest import FIXTURE_ALFRED, ROOM


def outcome(episode: str, success: bool, failures: int, steps: int = 5, ratio: float = 1.0) -> dict:
    return {"episode": episode, "task_type": "pick_and_place_simple", "success": success, "goal_conditions": ratio,
            "steps": steps, "expert_steps": 5, "stopped": True, "failures_injected": failures,
            "failures_planned": failures, "precondition_failures": 0}


def test_summary_defines_recovery_over_episodes_with_failures() -> None:
    summary = summarize([outcome("a", True, 0), outcome("b", True, 2, steps=9), outcome("c", False, 1, ratio=0.5),
                         outcome("d", False, 0, ratio=0.0)])
    assert summary["episodes"] == 4 and summary["episodes_succeeded"] == 2 and summary["success_rate"] == 50.0
    assert summary["goal_condition_rate"] == 62.5
    assert summary["steps_per_episode"] == 6.0 and summary["steps_vs_expert"] == 1.2
    assert summary["failures_injected"] == 3 and summary["episodes_with_failures"] == 2
    assert summary["episodes_recovered"] == 1 and summary["failures_recovered"] == 2
    assert summary["recovery_rate"] == 50.0 and summary["success_rate_without_failures"] == 50.0
    assert summary["per_task_type"]["pick_and_place_simple"]["episodes"] == 4
    assert summarize([outcome("a", True, 0)])["recovery_rate"] is None
    with pytest.raises(InvalidInput):
        summarize([])


def test_the_expert_succeeds_without_failures_and_fails_open_loop_with_them(fixture_episodes, scenes) -> None:
    expert = make_closed_loop_planner(planner="expert")
    clean = summarize(rollout(fixture_episodes, expert, seed=1, scene_objects=scenes, size=32, progress=False))
    assert clean["success_rate"] == 100.0 and clean["failures_injected"] == 0
    assert clean["steps_per_episode"] == clean["expert_steps_per_episode"]
    failing = summarize(rollout(fixture_episodes, expert, 1, 1.0, scenes, 32, batch_episodes=3, progress=False))
    assert failing["episodes_with_failures"] == len(fixture_episodes) and failing["success_rate"] < 100.0


@pytest.mark.parametrize("name", ["oracle-template", "film"])
def test_template_planners_run_their_plan_without_replanning(name, fixture_episodes, scenes) -> None:
    templates = make_closed_loop_planner(planner=name)
    outcomes = rollout(fixture_episodes, templates, seed=0, scene_objects=scenes, size=32, progress=False)
    assert all(o["stopped"] for o in outcomes)
    templates.begin(fixture_episodes)
    assert [o["steps"] for o in outcomes] == [len(plan) for plan in templates.plans]
    assert all(plan[-1] == SubGoal("Stop") and plan[0].action == "Navigate" for plan in templates.plans)


def test_a_plan_replay_stops_past_its_plan(fixture_episodes, scenes) -> None:
    replay = PlanReplay("one", lambda episode: [SubGoal("Navigate", "Fridge")])
    replay.begin(fixture_episodes[:1])
    run = EpisodeRun(fixture_episodes[0], scene_objects=scenes)
    run.execute(replay.plan([0], [run])[0])
    assert replay.plan([0], [run]) == [SubGoal("Stop")]


@pytest.mark.parametrize("name", ["hapfi-lang-synth", "hapfi-full"])
def test_checkpoints_run_closed_loop_batched_as_one_at_a_time(name, fixture_episodes, scenes) -> None:
    planner = CheckpointRollout(str(find_shipped_model(name)))
    chosen = fixture_episodes[:3]
    batched = rollout(chosen, planner, 4, 0.5, scenes, 64, batch_episodes=3, progress=False)
    for episode, together in zip(chosen, batched, strict=True):
        streaming = StreamingPlanner(planner.model, planner.tokenizer)
        streaming.reset(episode.instruction)
        run = EpisodeRun(episode, 4, 0.5, scenes, 64)
        while not run.done:
            seen = run.observation()
            message = seen.detections
            subgoal = streaming.step(seen.image, message["detections"], message["width"], message["height"]).subgoal
            streaming.executed(subgoal, run.execute(subgoal)["success"])
        alone = run.outcome()
        assert (alone["steps"], alone["success"], alone["failures"]) == (
            together["steps"], together["success"], together["failures"])
    assert planner.uses_frames == (name == "hapfi-full")


def test_rollout_command_prints_a_table_and_json_last(tmp_path, capsys) -> None:
    scene_file = tmp_path / "scene_objects.json"
    scene_file.write_text(json.dumps({"FloorPlan1": ROOM}))
    code = cli.main(["rollout", "--planner", "expert", "--alfred-dir", str(FIXTURE_ALFRED), "--split", "train",
                     "--failure-rate", "0.5", "--seed", "3", "--size", "32", "--scene-objects", str(scene_file),
                     "--limit", "7", "--json"])
    out = capsys.readouterr().out
    assert code == 0 and "Success" in out and "per task type" in out
    result = json.loads(out.strip().splitlines()[-1])
    assert result["episodes"] == 7 and result["planner"] == "expert" and result["failure_rate"] == 0.5
    for key in ("success_rate", "goal_condition_rate", "steps_per_episode", "expert_steps_per_episode",
                "failures_injected", "episodes_recovered", "recovery_rate"):
        assert key in result


def test_rollout_trace_has_every_step_of_every_episode(tmp_path, capsys) -> None:
    scene_file = tmp_path / "scene_objects.json"
    scene_file.write_text(json.dumps({"FloorPlan1": ROOM}))
    trace = tmp_path / "out" / "trace.jsonl"
    code = cli.main(["rollout", "--planner", "expert", "--alfred-dir", str(FIXTURE_ALFRED), "--split", "train",
                     "--failure-rate", "1", "--seed", "3", "--size", "32", "--scene-objects", str(scene_file),
                     "--limit", "4", "--trace", str(trace), "--json"])
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    runs = [json.loads(line) for line in trace.read_text().splitlines()]
    assert code == 0 and len(runs) == result["episodes"] == 4
    for run in runs:
        steps = run["steps"]
        assert [step["step"] for step in steps] == list(range(run["outcome"]["steps"]))
        assert [step["subgoal"] for step in steps] == run["expert_plan"][:len(steps)]
        injected = [step["step"] for step in steps if "failure" in step]
        assert injected == [failure["step"] for failure in run["outcome"]["failures"]]
        assert all({"place", "held", "success"} <= set(step) for step in steps)
    assert sum(len(run["outcome"]["failures"]) for run in runs) > 0


def test_rollout_on_the_train_holdout_runs_only_its_trajectories(tmp_path, capsys) -> None:
    from hapfi_ros.training.holdout import in_holdout

    scene_file = tmp_path / "scene_objects.json"
    scene_file.write_text(json.dumps({"FloorPlan1": ROOM}))
    held = [e for e in load_episodes(FIXTURE_ALFRED, "train") if in_holdout(e.episode_id, 0.5)]
    assert 0 < len(held) < len(load_episodes(FIXTURE_ALFRED, "train"))
    code = cli.main(["rollout", "--planner", "expert", "--alfred-dir", str(FIXTURE_ALFRED), "--split", "train",
                     "--size", "32", "--scene-objects", str(scene_file), "--train-holdout", "0.5", "--json"])
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0 and result["episodes"] == len(held) and result["train_holdout"] == 0.5


def test_the_train_holdout_needs_the_train_split(capsys) -> None:
    code = cli.main(["rollout", "--planner", "expert", "--alfred-dir", str(FIXTURE_ALFRED), "--train-holdout"])
    assert code == 2 and "give --split train" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--planner", "expert", "--failure-rate", "2"], "failure rate must be between 0 and 1"),
    (["--planner", "expert", "--classifier", "x"], "--classifier applies to --planner film only"),
    (["--planner", "film", "--navigate-target", "object"], "--navigate-target applies to --planner expert only"),
    (["--checkpoint", "no/such/folder"], "no/such/folder"),
])
def test_rollout_command_refuses_bad_arguments(extra, message, tmp_path, capsys) -> None:
    scene_file = tmp_path / "scene_objects.json"
    scene_file.write_text("{}")
    code = cli.main(["rollout", *extra, "--alfred-dir", str(FIXTURE_ALFRED), "--split", "train",
                     "--scene-objects", str(scene_file)])
    assert code == 2 and message in capsys.readouterr().err


def test_workers_fork_only_from_a_one_thread_process() -> None:
    """A child forked after libgomp's pool started can hang: with more than one torch thread the work stays here."""
    import os

    import torch

    from hapfi_ros.closed_loop import in_workers

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert set(in_workers(lambda index: os.getpid(), 4, workers=2)) == {os.getpid()}
        torch.set_num_threads(1)
        assert set(in_workers(lambda index: os.getpid(), 4, workers=2)) - {os.getpid()}
    finally:
        torch.set_num_threads(threads)


def test_workers_give_the_outcomes_and_traces_of_one_process(fixture_episodes, scenes) -> None:
    """Batches shared out to two forked processes (one torch thread each): the same outcomes and traces, in episode
    order, as the batches run in this process on one thread."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        planner = CheckpointRollout(str(find_shipped_model("hapfi-full")))
        runs = {}
        for workers in (1, 2):
            traces: list[dict] = []
            outcomes = rollout(fixture_episodes[:3], planner, 4, 0.5, scenes, 64, batch_episodes=1, progress=False,
                               finished=traces.append, workers=workers)
            runs[workers] = (outcomes, traces)
    finally:
        torch.set_num_threads(threads)
    assert runs[1] == runs[2]
    assert [trace["episode"] for trace in runs[2][1]] == [episode.episode_id for episode in fixture_episodes[:3]]
    assert [trace["outcome"] for trace in runs[2][1]] == runs[2][0]
    with pytest.raises(InvalidInput, match="workers"):
        rollout(fixture_episodes[:2], planner, workers=0, progress=False)
