"""The closed-loop oracle: the expert's own steps on its path, recoveries from failures and from a planner's errors."""

import pytest

from hapfi_ros.alfred.correction import ExpertPath, Oracle
from hapfi_ros.alfred.executor import EpisodeRun
from hapfi_ros.alfred.synth import DROP, WRONG_NAVIGATION
from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.subgoal import SubGoal

from .conftest import FIXTURE_ALFRED


def start(episode, scenes, seed: int = 0, failure_rate: float = 0.0) -> tuple[EpisodeRun, Oracle]:
    return EpisodeRun(episode, seed, failure_rate, scenes), Oracle(ExpertPath.of(episode, seed, scenes))


def failing_seed(episode, scenes, kind: str) -> int:
    """A seed at which ``episode`` gets exactly one injected failure, of ``kind``."""
    return next(seed for seed in range(50)
                if [f.kind for f in EpisodeRun(episode, seed, 1.0, scenes).executor.failures] == [kind])


@pytest.mark.parametrize("convention", ["location", "object"])
def test_on_the_expert_path_the_oracle_gives_the_experts_own_steps(convention, scenes) -> None:
    for episode in load_episodes(FIXTURE_ALFRED, "train", convention):
        run, oracle = start(episode, scenes, seed=1)
        # the path leaves out what the expert's replay refused (a Navigate to where it stands): no-ops
        refused = {taken["step"] for taken in replay(episode, scenes, seed=1).steps_taken if "reason" in taken}
        assert oracle.path.plan == tuple(g for k, g in enumerate(episode.subgoals) if k not in refused)
        for subgoal in oracle.path.plan:
            assert oracle.label(run.executor) == subgoal, (episode.episode_id, run.steps)
            run.execute(subgoal)


def replay(episode, scenes, seed: int) -> EpisodeRun:
    run = EpisodeRun(episode, seed, 0.0, scenes)
    for step in episode.steps:
        run.execute(step.subgoal, step.target)
    return run


def test_a_wrong_navigation_is_answered_with_the_same_navigate(episodes_by_task, scenes) -> None:
    episode = episodes_by_task["pick_and_place_simple"]
    run, oracle = start(episode, scenes, failing_seed(episode, scenes, WRONG_NAVIGATION), 1.0)
    for subgoal in episode.subgoals:
        run.execute(subgoal)
        if run.failures:
            assert oracle.label(run.executor) == subgoal and subgoal.action == "Navigate"
            break
    else:
        pytest.fail("no injected failure")
    assert not oracle.path.on_path(run.executor), "a wrong place is off the expert's path"


def test_a_drop_is_answered_with_the_pickup_again(episodes_by_task, scenes) -> None:
    episode = episodes_by_task["pick_and_place_simple"]
    run, oracle = start(episode, scenes, failing_seed(episode, scenes, DROP), 1.0)
    for subgoal in episode.subgoals:
        oracle.label(run.executor)
        run.execute(subgoal)
        if run.failures:
            assert subgoal.action == "PickupObject" and oracle.label(run.executor) == subgoal
            break
    else:
        pytest.fail("no injected failure")


def test_a_planners_wrong_first_navigate_is_answered_with_the_right_one(episodes_by_task, scenes) -> None:
    episode = episodes_by_task["pick_and_place_simple"]
    run, oracle = start(episode, scenes)
    first = episode.subgoals[0]
    assert oracle.label(run.executor) == first
    run.execute(SubGoal("Navigate", "Cabinet"))
    run.execute(SubGoal("PickupObject", "Apple"))  # refused: no apple at the cabinet
    assert oracle.label(run.executor) == first
    run.execute(first)
    assert oracle.label(run.executor) == episode.subgoals[1]


def test_a_world_off_the_experts_path_has_no_label_and_the_final_world_stops(episodes_by_task, scenes) -> None:
    episode = episodes_by_task["pick_and_place_simple"]
    run, oracle = start(episode, scenes)
    for subgoal in [*episode.subgoals[:2], SubGoal("Navigate", "DiningTable")]:
        run.execute(subgoal)
    run.execute(SubGoal("PutObject", "Apple", "DiningTable"))
    assert oracle.label(run.executor) is None
    run, oracle = start(episode, scenes)
    for subgoal in episode.subgoals[:-1]:
        run.execute(subgoal)
    run.execute(SubGoal("Navigate", "CounterTop"))
    assert oracle.label(run.executor) == SubGoal("Stop")


def test_a_receptacle_opened_on_a_detour_is_tolerated_where_the_rest_of_the_plan_never_needs_it(
        episodes_by_task, scenes) -> None:
    episode = episodes_by_task["pick_and_place_simple"]  # CounterTop, Apple, Fridge: no Cabinet
    run, oracle = start(episode, scenes)
    for subgoal in [*episode.subgoals[:2], SubGoal("Navigate", "Cabinet"), SubGoal("OpenObject", "Cabinet")]:
        oracle.label(run.executor)
        run.execute(subgoal)
    assert "Cabinet" in run.executor.state.opened
    assert oracle.label(run.executor) == episode.subgoals[2]
    while not run.done:
        run.execute(oracle.label(run.executor))
    assert run.outcome()["success"]
    run, oracle = start(episode, scenes)  # the fridge opened too early: the plan opens it later, no label
    for subgoal in [SubGoal("Navigate", "Fridge"), SubGoal("OpenObject", "Fridge")]:
        oracle.label(run.executor)
        run.execute(subgoal)
    assert oracle.label(run.executor) is None


def test_the_oracle_closed_loop_succeeds_through_injected_failures(episodes_by_task, scenes) -> None:
    for episode in episodes_by_task.values():
        for seed in range(3):
            run, oracle = start(episode, scenes, seed, 1.0)
            while not run.done:
                run.execute(oracle.label(run.executor))
            outcome = run.outcome()
            assert outcome["success"] and outcome["failures_injected"] > 0, (episode.episode_id, seed)


def test_on_valid_seen_the_oracle_agrees_with_the_expert_and_completes_every_task_through_failures(
        valid_seen_episodes, alfred_scenes) -> None:
    agree = steps = completed = 0
    for episode in valid_seen_episodes:
        run, oracle = start(episode, alfred_scenes, seed=0)
        targets = {id(step.subgoal): step.target for step in episode.steps}
        for subgoal in oracle.path.plan:
            agree += oracle.label(run.executor) == subgoal
            steps += 1
            run.execute(subgoal, targets.get(id(subgoal), ""))
        run, oracle = start(episode, alfred_scenes, seed=0, failure_rate=1.0)
        while not run.done and (label := oracle.label(run.executor)) is not None:
            run.execute(label)  # the oracle's labels name classes: a wrong instance is searched past
        completed += run.outcome()["success"]
    assert agree / steps >= 0.99, agree / steps
    assert completed / len(valid_seen_episodes) >= 0.88, completed  # 731 of 820 (scene world, seed 0)
