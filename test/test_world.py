"""World-state simulation along real ALFRED sub-goal sequences."""

import numpy as np
import pytest

from hapfi_ros.alfred.world import SLICE_PIECES, SLICEABLE, WorldState, is_fixed_receptacle, simulate, sliced_name
from hapfi_ros.vocab import TASK_TYPES


def one_per_task_type(episodes):
    chosen = {}
    for episode in episodes:
        chosen.setdefault(episode.task_type, episode)
    assert sorted(chosen) == sorted(TASK_TYPES)
    return list(chosen.values())


def count_anywhere(state: WorldState, name: str) -> int:
    return sum(objects.count(name) for objects in state.contents.values())


def test_each_task_type_follows_its_plan(valid_seen_episodes, alfred_scenes):
    for episode in one_per_task_type(valid_seen_episodes):
        states = simulate(episode, alfred_scenes[episode.floor_plan], np.random.default_rng(1))
        assert len(states) == len(episode.steps) + 1
        for step, before, after in zip(episode.steps, states, states[1:], strict=False):
            action, name, receptacle = step.subgoal.action, step.subgoal.object, step.subgoal.receptacle
            if action == "PickupObject":
                assert before.at_place(name) is not None, f"{episode.episode_id}: {name} not in view before pickup"
                assert after.held == name
                assert count_anywhere(after, name) == count_anywhere(before, name) - 1
            elif action == "PutObject":
                assert before.held == name and after.held is None
                assert after.contents[receptacle].count(name) == before.contents.get(receptacle, []).count(name) + 1
            elif action == "OpenObject":
                assert name in after.opened
            elif action == "CloseObject":
                assert name not in after.opened
            elif action == "ToggleObjectOn":
                assert name in after.toggled_on
            elif action == "ToggleObjectOff":
                assert name not in after.toggled_on
            elif action == "SliceObject" and name in SLICEABLE:
                assert count_anywhere(after, name) == count_anywhere(before, name) - 1
                pieces = count_anywhere(after, sliced_name(name)) - count_anywhere(before, sliced_name(name))
                assert pieces == SLICE_PIECES
            elif action == "Navigate" and is_fixed_receptacle(name):
                assert after.place == name


def test_every_put_is_of_the_held_object_over_the_split(valid_seen_episodes, alfred_scenes):
    for episode in valid_seen_episodes:
        states = simulate(episode, alfred_scenes.get(episode.floor_plan, []), np.random.default_rng(0))
        for step, before in zip(episode.steps, states, strict=False):
            if step.subgoal.action == "PutObject":
                assert before.held == step.subgoal.object, episode.episode_id
            if step.subgoal.action == "PickupObject":
                assert before.held is None, episode.episode_id


def test_movable_receptacle_carries_its_contents(valid_seen_episodes, alfred_scenes):
    episode = next(e for e in valid_seen_episodes if e.task_type == "pick_and_place_with_movable_recep"
                   and any(s.subgoal.action == "PickupObject" and s.subgoal.object in ("Bowl", "Plate", "Pot", "Pan",
                                                                                         "Mug", "Cup", "Box")
                           for s in e.steps[3:]))
    states = simulate(episode, alfred_scenes[episode.floor_plan], np.random.default_rng(0))
    for step, before, after in zip(episode.steps, states, states[1:], strict=False):
        if step.subgoal.action == "PickupObject" and step.subgoal.object in after.contents and after.contents[
                step.subgoal.object]:
            assert after.held == step.subgoal.object
            assert after.container_of(step.subgoal.object) is None  # in the hand, its contents with it
            assert after.contents[step.subgoal.object] == before.contents[step.subgoal.object]
            return
    pytest.fail(f"{episode.episode_id}: no filled movable receptacle picked up")


def test_closed_receptacle_hides_contents():
    state = WorldState(location="Fridge", place="Fridge", contents={"Fridge": ["Apple"]})
    assert state.visible_contents("Fridge") == []
    state.opened.add("Fridge")
    assert state.visible_contents("Fridge") == ["Apple"]


def test_simulation_is_deterministic_for_a_seed(valid_seen_episodes, alfred_scenes):
    episode = valid_seen_episodes[40]
    first = simulate(episode, alfred_scenes[episode.floor_plan], np.random.default_rng(7))
    again = simulate(episode, alfred_scenes[episode.floor_plan], np.random.default_rng(7))
    assert [s.contents for s in first] == [s.contents for s in again]
    assert [s.place for s in first] == [s.place for s in again]
