"""ALFRED json_2.1.0 trajectories read as sub-goal episodes: the project's fixtures and the real data."""

from collections import Counter

import pytest

from hapfi_ros.alfred.trajectories import LoadReport, load_episodes, object_type
from hapfi_ros.cli import main
from hapfi_ros.errors import InvalidInput
from hapfi_ros.vocab import TASK_TYPES

from .conftest import FIXTURE_ALFRED


def words(episode) -> list[str]:
    return [step.subgoal.words() for step in episode.steps]


def by_type(episodes) -> dict:
    return {episode.task_type: episode for episode in episodes}


def test_object_ids_parse_to_types() -> None:
    assert object_type("Apple|+00.00|+00.98|+00.51") == "Apple"
    assert object_type("Sink|+00.71|+00.82|-01.77|SinkBasin") == "SinkBasin"
    assert object_type("Apple|+01.23|+01.07|+03.23|AppleSliced_2") == "AppleSliced"


def test_fixture_episodes_cover_every_task_type_with_one_episode_per_annotation() -> None:
    episodes = load_episodes(FIXTURE_ALFRED, "train")
    assert {episode.task_type for episode in episodes} == set(TASK_TYPES)
    look = [episode for episode in episodes if episode.task_type == "look_at_obj_in_light"]
    assert [episode.episode_id for episode in look] == ["trial_T0000_000001:0", "trial_T0000_000001:1"]
    assert look[0].steps == look[1].steps and look[0].instruction != look[1].instruction


def test_location_convention_follows_alfreds_plan() -> None:
    episodes = by_type(load_episodes(FIXTURE_ALFRED, "train"))
    assert words(episodes["pick_clean_then_place_in_recep"]) == [
        "Navigate CounterTop", "PickupObject Mug", "Navigate SinkBasin", "PutObject Mug SinkBasin",
        "ToggleObjectOn Faucet", "ToggleObjectOff Faucet", "PickupObject Mug", "Navigate Cabinet",
        "OpenObject Cabinet", "PutObject Mug Cabinet", "CloseObject Cabinet", "Stop"]
    heat = words(episodes["pick_heat_then_place_in_recep"])
    assert heat[:5] == ["Navigate CounterTop", "PickupObject Knife", "SliceObject Apple", "Navigate SinkBasin",
                        "PutObject Knife SinkBasin"]
    assert "PickupObject AppleSliced" in heat and "PutObject AppleSliced Microwave" in heat


def test_object_convention_targets_the_next_interaction_with_the_same_step_count() -> None:
    location = by_type(load_episodes(FIXTURE_ALFRED, "train", "location"))
    target = by_type(load_episodes(FIXTURE_ALFRED, "train", "object"))
    for task_type in TASK_TYPES:
        assert len(location[task_type].steps) == len(target[task_type].steps)
    assert words(target["pick_and_place_simple"]) == [
        "Navigate Apple", "PickupObject Apple", "Navigate Fridge", "OpenObject Fridge",
        "PutObject Apple Fridge", "CloseObject Fridge", "Stop"]
    assert words(target["pick_two_obj_and_place"])[2] == "Navigate Desk"


def test_steps_link_back_to_the_frame_seen_after_the_previous_step() -> None:
    simple = by_type(load_episodes(FIXTURE_ALFRED, "train"))["pick_and_place_simple"]
    # Fixture: each Navigate has 3 low actions, each low action 2 images.
    assert [step.image_index for step in simple.steps] == [0, 6, 8, 14, 16, 18, 19]
    assert [step.high_idx for step in simple.steps] == [0, 1, 2, 3, 3, 3, 4]
    assert simple.steps[-1].subgoal.action == "Stop"


def test_test_split_files_are_skipped_and_counted() -> None:
    report = LoadReport()
    assert load_episodes(FIXTURE_ALFRED, "tests_seen", report=report) == []
    assert report.trajectories == 1 and report.skipped_without_plan == 1


def test_a_broken_file_names_the_file_and_the_field() -> None:
    with pytest.raises(InvalidInput, match=r"trial_T0000_000101/traj_data.json: missing field 'plan.low_actions'"):
        load_episodes(FIXTURE_ALFRED, "broken")


def test_missing_split_and_missing_folder_are_clear_errors(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="no split folder"):
        load_episodes(FIXTURE_ALFRED, "valid_unseen")
    with pytest.raises(FileNotFoundError, match="not found"):
        load_episodes(tmp_path / "nothing", "train")


def test_data_stats_cli_prints_json_last(capsys) -> None:
    assert main(["data", "stats", "--alfred-dir", str(FIXTURE_ALFRED), "--split", "train", "--json"]) == 0
    import json
    stats = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert stats["trajectories"] == 7 and stats["annotations"] == 8 and stats["unmapped"] == 0
    assert stats["steps"] == sum(stats["actions"].values())
    assert main(["data", "stats", "--alfred-dir", str(FIXTURE_ALFRED), "--split", "broken"]) == 2


def test_real_valid_seen_maps_every_target(valid_seen_tar) -> None:
    report = LoadReport()
    episodes = load_episodes(valid_seen_tar, "valid_seen", report=report)
    assert report.trajectories == 251 and len(episodes) == 820 and not report.unmapped
    lengths = [len(episode.steps) for episode in episodes]
    assert 3 <= min(lengths) and max(lengths) <= 29
    assert all(episode.steps[-1].subgoal.action == "Stop" for episode in episodes)
    kinds = Counter(step.subgoal.action for episode in episodes for step in episode.steps)
    assert kinds["Stop"] == 820 and kinds["Navigate"] > 0 and kinds["SliceObject"] > 0
    objects = load_episodes(valid_seen_tar, "valid_seen", "object")
    assert [len(e.steps) for e in objects] == lengths


def test_real_train_maps_every_target(train_tar) -> None:
    report = LoadReport()
    episodes = load_episodes(train_tar, "train", report=report)
    assert report.trajectories == 6574 and len(episodes) == 21025 and not report.unmapped
    assert sum(len(episode.steps) for episode in episodes) == 224881
