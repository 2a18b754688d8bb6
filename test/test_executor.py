"""The symbolic executor: ALFRED's preconditions, injected failures, goal conditions, expert plans on real data."""

import random
from copy import deepcopy
from dataclasses import replace

import numpy as np
import pytest

from hapfi_ros.alfred.executor import EpisodeRun, Executor, Failure, default_step_limit, planned_failures
from hapfi_ros.alfred.goals import CLEANED, COOLED, HEATED, Changes, Goal, TaskArguments, is_pickupable
from hapfi_ros.alfred.scene_table import load_scene_table
from hapfi_ros.alfred.scene_world import REACH_M
from hapfi_ros.alfred.synth import DROP, WRONG_NAVIGATION, render_episode
from hapfi_ros.alfred.trajectories import load_episodes, with_location_targets
from hapfi_ros.alfred.world import WorldState
from hapfi_ros.errors import InvalidInput
from hapfi_ros.refusals import REFUSALS
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import TASK_TYPES

from .conftest import FIXTURE_ALFRED


def sg(action: str, obj: str = "empty", receptacle: str = "empty") -> SubGoal:
    return SubGoal(action, obj, receptacle)


def kitchen(**changes) -> WorldState:
    state = WorldState(location="CounterTop", place="CounterTop", contents={
        "CounterTop": ["Apple", "Bowl"], "Bowl": ["Egg"], "Fridge": ["Tomato"], "SinkBasin": [], "Cabinet": [],
        "Microwave": [], "DiningTable": ["Knife"], "Drawer": []})
    for name, value in changes.items():
        setattr(state, name, value)
    return state


@pytest.fixture
def executor(episodes_by_task, scenes):
    executor = Executor(episodes_by_task["pick_and_place_simple"], seed=0, scene_objects=scenes)
    executor.state = kitchen()
    return executor


def refused(executor: Executor, subgoal: SubGoal, reason: str, detail: str = "") -> None:
    before = deepcopy(executor.state)
    result = executor.execute(subgoal)
    assert not result.success and result.reason == reason and detail in result.detail, result
    assert reason in REFUSALS
    assert executor.state == before, "a failed precondition must leave the world unchanged"


def test_pickup_needs_an_empty_hand_and_the_object_within_reach(executor) -> None:
    refused(executor, sg("PickupObject", "Tomato"), "not_here", "no Tomato within reach")
    refused(executor, sg("PickupObject", "CounterTop"), "not_pickupable")
    assert executor.execute(sg("PickupObject", "Egg")).success  # in the bowl at the place
    assert executor.state.held == "Egg" and executor.state.contents["Bowl"] == []
    refused(executor, sg("PickupObject", "Apple"), "hand_full", "the hand holds Egg")


def test_closed_doors_hide_and_block(executor) -> None:
    assert executor.execute(sg("Navigate", "Fridge")).success
    refused(executor, sg("PickupObject", "Tomato"), "inside_closed")
    refused(executor, sg("OpenObject", "Microwave"), "not_in_front", "Microwave is not in front")
    refused(executor, sg("OpenObject", "CounterTop"), "not_openable")
    assert executor.execute(sg("OpenObject", "Fridge")).success
    assert executor.execute(sg("PickupObject", "Tomato")).success
    assert executor.execute(sg("CloseObject", "Fridge")).success
    refused(executor, sg("PutObject", "Tomato", "Fridge"), "inside_closed", "Fridge is closed")


def test_put_needs_the_object_in_hand_and_the_receptacle_in_front(executor) -> None:
    refused(executor, sg("PutObject", "Apple", "CounterTop"), "hand_empty", "Apple is not in hand")
    assert executor.execute(sg("PickupObject", "Apple")).success
    refused(executor, sg("PutObject", "Apple", "DiningTable"), "not_in_front")
    refused(executor, sg("PutObject", "Apple"), "no_receptacle")
    refused(executor, sg("PutObject", "Egg", "CounterTop"), "not_held", "the hand holds Apple")
    refused(executor, sg("Navigate", "Apple"), "already_holding")
    assert executor.execute(sg("PutObject", "Apple", "Bowl")).success  # a movable receptacle at the place
    assert executor.state.contents["Bowl"] == ["Egg", "Apple"] and executor.state.held is None


def test_toggle_and_slice(executor) -> None:
    refused(executor, sg("ToggleObjectOn", "Faucet"), "not_in_front", "Faucet is not in front")
    refused(executor, sg("ToggleObjectOn", "Apple"), "not_toggleable")
    refused(executor, sg("SliceObject", "Apple"), "hand_empty", "needs a knife")
    assert executor.execute(sg("Navigate", "SinkBasin")).success
    assert executor.execute(sg("ToggleObjectOn", "Faucet")).success  # the basin's fixture
    assert executor.execute(sg("Navigate", "Knife")).success and executor.state.place == "DiningTable"
    assert executor.execute(sg("PickupObject", "Knife")).success
    refused(executor, sg("SliceObject", "Apple"), "not_in_front")
    assert executor.execute(sg("Navigate", "CounterTop")).success
    refused(executor, sg("SliceObject", "Bowl"), "not_sliceable")
    assert executor.execute(sg("SliceObject", "Apple")).success
    assert executor.state.contents["CounterTop"].count("AppleSliced") == 3


def test_navigation_to_receptacles_objects_and_fixtures(executor) -> None:
    refused(executor, sg("Navigate", "Toilet"), "not_in_room", "no Toilet in this room")
    refused(executor, sg("Navigate", "Pencil"), "not_in_room")
    refused(executor, sg("Navigate", "Egg"), "already_there")  # in the bowl on the counter in front
    assert executor.execute(sg("Navigate", "Faucet")).success and executor.state.place == "SinkBasin"
    refused(executor, sg("Navigate", "SinkBasin"), "already_there")  # a no-op is refused, never a success
    assert executor.execute(sg("Navigate", "Egg")).success and executor.state.place == "CounterTop"
    assert executor.execute(sg("Navigate", "Cabinet")).success and executor.state.place == "Cabinet"


def test_no_op_is_refused_with_its_reason(executor) -> None:
    assert executor.execute(sg("Navigate", "Fridge")).success
    refused(executor, sg("CloseObject", "Fridge"), "already_closed")
    assert executor.execute(sg("OpenObject", "Fridge")).success
    refused(executor, sg("OpenObject", "Fridge"), "already_open")
    assert executor.execute(sg("Navigate", "Microwave")).success
    refused(executor, sg("ToggleObjectOff", "Microwave"), "already_off")
    assert executor.execute(sg("ToggleObjectOn", "Microwave")).success
    refused(executor, sg("ToggleObjectOn", "Microwave"), "already_on")


def test_effects_recorded_for_the_goal(executor) -> None:
    state = executor.state
    state.held, state.contents["CounterTop"] = "Apple", ["Bowl"]
    for subgoal in (sg("Navigate", "Microwave"), sg("OpenObject", "Microwave"), sg("PutObject", "Apple", "Microwave"),
                    sg("CloseObject", "Microwave"), sg("ToggleObjectOn", "Microwave"), sg("OpenObject", "Microwave"),
                    sg("PickupObject", "Apple"), sg("Navigate", "SinkBasin"), sg("PutObject", "Apple", "SinkBasin")):
        assert executor.execute(subgoal).success, subgoal
    assert executor.changes.of(executor.state, "SinkBasin") == [{HEATED}]
    assert executor.execute(sg("ToggleObjectOn", "Faucet")).success
    assert executor.changes.of(executor.state, "SinkBasin") == [{HEATED, CLEANED}]


def goal(task_type: str, target: str, parent: str = "empty", toggle: str = "empty", mrecep: str = "empty") -> Goal:
    whole = target.removesuffix("Sliced")
    return Goal(TaskArguments(task_type, whole, parent, mrecep, whole != target), toggle)


def room(held=None, place="CounterTop", **contents) -> WorldState:
    base = {"CounterTop": [], "Fridge": [], "SinkBasin": [], "Desk": [], "Microwave": []}
    return WorldState(location=place, place=place, held=held, contents={**base, **contents})


def test_goal_conditions_of_each_task_type() -> None:
    simple = goal("pick_and_place_simple", "Apple", "Fridge")
    assert simple.conditions(room(Fridge=["Apple"]), Changes()) == (1, 1)
    assert simple.conditions(room(held="Apple"), Changes()) == (0, 1)
    assert simple.conditions(room(Fridge=["AppleSliced"]), Changes()) == (1, 1)  # ALFRED's substring rule
    sliced = goal("pick_and_place_simple", "AppleSliced", "Fridge")
    assert sliced.conditions(room(Fridge=["Apple"]), Changes()) == (0, 2)
    assert sliced.conditions(room(CounterTop=["AppleSliced"]), Changes()) == (1, 2)
    assert sliced.conditions(room(Fridge=["AppleSliced"]), Changes()) == (2, 2)

    two = goal("pick_two_obj_and_place", "Pencil", "Desk")
    assert two.conditions(room(Desk=["Pencil"], CounterTop=["Pencil"]), Changes()) == (1, 2)
    assert two.conditions(room(Desk=["Pencil", "Pen", "Pencil"]), Changes()) == (2, 2)

    look = goal("look_at_obj_in_light", "AlarmClock", toggle="DeskLamp")
    lit = room(held="AlarmClock", place="Desk", Desk=["DeskLamp"])
    assert look.conditions(lit, Changes()) == (1, 2)
    lit.toggled_on.add("DeskLamp")
    assert look.conditions(lit, Changes()) == (2, 2)
    lit.place = "CounterTop"  # the lamp on, out of view
    assert look.conditions(lit, Changes()) == (1, 2)

    for task, change, where in (("pick_clean_then_place_in_recep", CLEANED, "SinkBasin"),
                                ("pick_heat_then_place_in_recep", HEATED, "Microwave"),
                                ("pick_cool_then_place_in_recep", COOLED, "Fridge")):
        changed = goal(task, "Mug", "Desk")
        state = room(Desk=["Mug"], **{where: ["Mug"]})
        assert changed.conditions(state, Changes()) == (1, 3)
        assert changed.conditions(state, Changes({where: [{change}]})) == (2, 3)  # another mug changed
        assert changed.conditions(state, Changes({"Desk": [{change}]})) == (3, 3)

    movable = goal("pick_and_place_with_movable_recep", "Spoon", "Desk", mrecep="Cup")
    assert movable.conditions(room(CounterTop=["Cup"], Cup=["Spoon"]), Changes()) == (1, 3)
    assert movable.conditions(room(Desk=["Cup"], Cup=[]), Changes()) == (1, 3)
    assert movable.conditions(room(Desk=["Cup"], Cup=["Spoon"]), Changes()) == (3, 3)


def test_goal_from_pddl_params(episodes_by_task) -> None:
    episode = episodes_by_task["pick_heat_then_place_in_recep"]
    built = Goal.from_episode(episode)
    params = episode.pddl_params
    assert built.task.task_type == episode.task_type and built.task.parent_target == params["parent_target"]
    assert built.object_target == params["object_target"] + ("Sliced" if params["object_sliced"] else "")
    assert Goal.from_episode(replace(episode, pddl_params={**params, "toggle_target": "desklamp"})).toggle_target \
        == "DeskLamp"
    with pytest.raises(InvalidInput, match="needs pddl_params.object_target"):
        Goal.from_episode(replace(episode, pddl_params={}))


def run_plan(episode, subgoals, **kwargs) -> EpisodeRun:
    run = EpisodeRun(episode, **kwargs)
    for subgoal in subgoals:
        if run.done:
            break
        run.execute(subgoal)
    return run


def test_expert_plans_of_the_fixtures_succeed_in_both_conventions(episodes_by_task, scenes) -> None:
    assert sorted(episodes_by_task) == sorted(TASK_TYPES)
    for convention in ("location", "object"):
        for episode in load_episodes(FIXTURE_ALFRED, "train", convention):
            run = run_plan(episode, episode.subgoals, seed=1, scene_objects=scenes)
            outcome = run.outcome()
            assert outcome["success"], (convention, outcome)
            # the only refusals: a Navigate to where the agent stands (one receptacle per class here)
            assert {taken["reason"] for taken in run.steps_taken if "reason" in taken} <= {"already_there"}
            assert outcome["goal_conditions"] == 1.0 and outcome["steps"] == len(episode.steps)


def test_an_unfinished_or_overlong_episode_fails(episodes_by_task, scenes) -> None:
    episode = episodes_by_task["pick_cool_then_place_in_recep"]
    unfinished = run_plan(episode, [*episode.subgoals[:-3], SubGoal("Stop")], scene_objects=scenes).outcome()
    assert not unfinished["success"] and 0 < unfinished["goal_conditions"] < 1
    looping = run_plan(episode, [SubGoal("Navigate", "Fridge")] * 100, scene_objects=scenes)
    assert looping.done and looping.steps == default_step_limit(episode) == 2 * len(episode.steps) + 5
    assert not looping.outcome()["success"] and not looping.outcome()["stopped"]
    with pytest.raises(InvalidInput, match="is over"):
        looping.execute(SubGoal("Stop"))


def test_injected_failures_depend_on_seed_and_episode_only(episodes_by_task, scenes) -> None:
    episodes = list(episodes_by_task.values())
    planned = {(e.episode_id, seed): EpisodeRun(e, seed, 1.0, scenes).executor.failures
               for e in episodes for seed in range(6)}
    assert all(planned.values()), "every episode has failures at rate 1"
    assert all(len(failures) <= 2 for failures in planned.values())
    kinds = {failure.kind for failures in planned.values() for failure in failures}
    assert kinds == {WRONG_NAVIGATION, DROP}
    objects = {e.episode_id: e for e in load_episodes(FIXTURE_ALFRED, "train", "object")}
    for (episode_id, seed), failures in planned.items():
        assert EpisodeRun(objects[episode_id], seed, 1.0, scenes).executor.failures == failures
    assert not any(EpisodeRun(e, 0, 0.0, scenes).executor.failures for e in episodes)


def test_failures_strike_the_kth_execution_whatever_the_planner(episodes_by_task, scenes) -> None:
    episode = episodes_by_task["pick_and_place_simple"]
    seed = next(s for s in range(50) if [f.kind for f in EpisodeRun(episode, s, 1.0, scenes).executor.failures]
                == [WRONG_NAVIGATION])
    failure = EpisodeRun(episode, seed, 1.0, scenes).executor.failures[0]
    expert = run_plan(episode, episode.subgoals, seed=seed, failure_rate=1.0, scene_objects=scenes)
    # a refused sub-goal is not executed, so only the detour's Navigate counts before the expert's
    detour = [SubGoal("PickupObject", "CounterTop"), SubGoal("Navigate", "Cabinet"), *episode.subgoals]
    other = run_plan(episode, detour, seed=seed, failure_rate=1.0, scene_objects=scenes)
    for run, plan in ((expert, episode.subgoals), (other, detour)):
        [injected] = run.failures
        navigations = [index for index, subgoal in enumerate(plan) if subgoal.action == "Navigate"]
        assert injected["kind"] == WRONG_NAVIGATION and injected["step"] == navigations[failure.ordinal - 1]
        assert injected["shown"] != injected["intended"]
    assert not expert.outcome()["success"], "the open-loop expert does not see a silent wrong navigation"


def test_a_failure_drawn_on_a_refused_step_strikes_the_next_executed_one(episodes_by_task) -> None:
    episode = episodes_by_task["pick_and_place_simple"]
    navigates = [index for index, step in enumerate(episode.steps) if step.subgoal.action == "Navigate"]
    executed = [index != navigates[0] for index in range(len(episode.steps))]
    first = {navigates[0]: WRONG_NAVIGATION}
    assert planned_failures(episode, first) == [Failure(WRONG_NAVIGATION, "Navigate", 1)]
    assert planned_failures(episode, first, executed) == [Failure(WRONG_NAVIGATION, "Navigate", 1)]
    both = {navigates[0]: WRONG_NAVIGATION, navigates[1]: WRONG_NAVIGATION}
    assert planned_failures(episode, both, executed) == [
        Failure(WRONG_NAVIGATION, "Navigate", ordinal) for ordinal in range(1, min(2, len(navigates) - 1) + 1)], \
        "one failure per executed step"
    last = [index != navigates[-1] for index in range(len(episode.steps))]
    assert planned_failures(episode, {navigates[-1]: WRONG_NAVIGATION}, last) == [
        Failure(WRONG_NAVIGATION, "Navigate", len(navigates) - 1)], "else the one before"


def test_failures_are_silent_and_retries_recover(episodes_by_task, scenes) -> None:
    episode = episodes_by_task["pick_and_place_simple"]
    seed = next(s for s in range(50) if [f.kind for f in EpisodeRun(episode, s, 1.0, scenes).executor.failures]
                == [DROP])
    run = EpisodeRun(episode, seed, 1.0, scenes)
    for subgoal in episode.subgoals:
        report = run.execute(subgoal)
        assert report["success"], report
        if subgoal.action == "PickupObject" and run.failures and run.failures[-1]["step"] == report["step"]:
            assert run.executor.state.held is None  # dropped, reported done
            assert run.execute(subgoal)["success"] and run.executor.state.held == subgoal.object
    outcome = run.outcome()
    assert outcome["success"] and outcome["failures_injected"] == 1


def test_frames_are_rendered_like_synth_bags(episodes_by_task, scenes) -> None:
    episode = episodes_by_task["pick_two_obj_and_place"]
    run = EpisodeRun(episode, seed=2, scene_objects=scenes, size=64)
    observation = run.observation()
    assert observation is run.observation(), "one frame per step"
    assert observation.image.shape == (64, 64, 3) and observation.image.dtype == np.uint8
    bag_step = render_episode(with_location_targets(episode), 2, 64, 0.0, scenes).steps[0]
    assert set(observation.detections) == set(bag_step.detections)
    assert observation.detections["width"] == 64 and observation.stamp_ns == bag_step.stamp_ns
    assert observation.instruction == episode.instruction
    again = EpisodeRun(episode, seed=2, scene_objects=scenes, size=64)
    assert np.array_equal(again.observation().image, observation.image)
    run.execute(episode.subgoals[0])
    assert run.observation().step == 1


def replay_expert(episode, scenes, world: str | None = None) -> EpisodeRun:
    """The expert plan with ALFRED's instance of every step (``Step.target``), as the expert's replay runs it."""
    run = EpisodeRun(episode, scene_objects=scenes, world=world)
    for step in episode.steps:
        run.execute(step.subgoal, step.target)
    return run


def expert_summary(episodes, scenes, world: str | None = None) -> tuple[float, float, list]:
    """(success rate, share without a refusal other than already_there, the failures)."""
    runs = [replay_expert(episode, scenes, world) for episode in episodes]
    failed = [run.episode.episode_id for run in runs if not run.outcome()["success"]]
    clean = [run for run in runs if all(t.get("reason", "already_there") == "already_there" for t in run.steps_taken)]
    return 1 - len(failed) / len(runs), len(clean) / len(runs), failed


@pytest.mark.parametrize("world", ["scene", "plan"])
def test_expert_plans_succeed_on_valid_seen(valid_seen_episodes, alfred_scenes, world) -> None:
    assert len(valid_seen_episodes) == 820
    success, clean, failed = expert_summary(valid_seen_episodes, alfred_scenes, world)
    assert success >= 0.995 and clean >= 0.98, (success, clean, failed)


def test_expert_plans_succeed_on_a_train_sample(train_tar, alfred_scenes) -> None:
    episodes = random.Random(0).sample(load_episodes(train_tar, "train"), 1000)
    success, clean, failed = expert_summary(episodes, alfred_scenes)
    # all of train: 6569 of 6574 trajectories (99.92 %; benchmarks/expert_replay.py, docs/closed_loop.md)
    assert success >= 0.995 and clean >= 0.98, (success, clean, failed)


def test_navigate_by_class_searches_the_instances(valid_seen_episodes, alfred_scenes) -> None:
    """Without ALFRED's instance a Navigate goes to the nearest instance not yet gone to: the expert's class-level
    plan then often faces another drawer or counter than ALFRED's (so searching is needed), never a class twice
    before every instance of it has been seen."""
    table = load_scene_table()
    episode = max(valid_seen_episodes,
                  key=lambda e: sum(row[0] == "Drawer" for row in table[e.floor_plan]["receptacles"]))
    executor = EpisodeRun(episode, scene_objects=alfred_scenes, world="scene").executor
    drawers = [key for key in executor.state.contents if key.startswith("Drawer|")]
    assert len(drawers) > 2
    seen = [executor.state.place] if executor.state.place in drawers else []
    while len(seen) < len(drawers):
        assert executor.execute(SubGoal("Navigate", "Drawer")).success
        seen.append(executor.state.place)
    assert sorted(seen) == sorted(drawers), "each drawer once before any again"
    assert executor.execute(SubGoal("Navigate", "Drawer")).success and executor.state.place in drawers



def test_what_the_agent_put_down_within_reach_can_be_taken_back(valid_seen_episodes, alfred_scenes) -> None:
    """Standing at a counter, the agent puts what it holds into the basin beside it and picks it up again
    without going there (ALFRED's clean plans do): a PickupObject takes what the agent put down itself within
    reach, and still nothing else that lies there."""
    for episode in valid_seen_episodes:
        executor = EpisodeRun(episode, scene_objects=alfred_scenes, world="scene").executor
        state, builder = executor.state, executor.builder
        pairs = [(counter, basin) for counter in state.contents for basin in state.contents
                 if counter.startswith("CounterTop|") and basin.startswith("SinkBasin|")
                 and builder.room.distance(counter, basin) <= REACH_M
                 and any(is_pickupable(name) for name in state.contents[counter])]
        if pairs:
            break
    state.place = pairs[0][0]
    name = next(name for name in state.contents[state.place] if is_pickupable(name))
    assert executor.execute(SubGoal("PickupObject", name)).success
    basin = builder.in_reach(executor.state, "SinkBasin")
    assert executor.execute(SubGoal("PutObject", name, "SinkBasin")).success
    assert executor.state.place == state.place and name in executor.state.contents[basin]
    others = [other for other in executor.state.contents[basin] if is_pickupable(other)
              and other not in (name, *executor.state.contents[state.place])]
    if others:
        assert executor.check(SubGoal("PickupObject", others[0]))[0] == "not_here"
    in_basin = executor.state.contents[basin].count(name)
    assert executor.execute(SubGoal("PickupObject", name)).success and executor.state.held == name
    assert executor.state.contents[basin].count(name) == in_basin - 1


def test_synthetic_bags_show_the_episodes_own_room(valid_seen_episodes, alfred_scenes) -> None:
    """``render_episode`` draws an episode that carries its scene in its own room, as the closed loop does."""
    episode = valid_seen_episodes[7]
    bag = render_episode(episode, 3, 64, 0.5, alfred_scenes)
    run = EpisodeRun(episode, 3, 0.5, alfred_scenes, size=64)
    assert bag.metadata["world"] == run.world == "scene"
    assert np.array_equal(bag.steps[0].image, run.observation().image)
    assert bag.steps[0].detections == run.observation().detections
    plan = render_episode(episode, 3, 64, 0.5, alfred_scenes, world="plan")
    assert plan.metadata["world"] == "plan" and not np.array_equal(plan.steps[0].image, bag.steps[0].image)
