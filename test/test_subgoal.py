"""Vocabularies and the SubGoal value type."""

import json

import pytest

from hapfi_ros import vocab
from hapfi_ros.errors import InvalidInput
from hapfi_ros.subgoal import SubGoal, as_words, history_string


def test_vocabulary_sizes_match_the_paper_plus_the_documented_extras() -> None:
    assert len(vocab.ACTIONS) == 9
    assert len(vocab.ALFRED_OBJECTS) == 108
    assert len(vocab.RECEPTACLES) == 38 and vocab.RECEPTACLES[0] == vocab.EMPTY
    assert set(vocab.EXTRA_TARGETS) <= set(vocab.OBJECTS)
    assert set(vocab.ALFRED_RECEPTACLES) <= set(vocab.OBJECTS)
    assert len(set(vocab.OBJECTS)) == len(vocab.OBJECTS)


def test_vocabularies_equal_the_shared_alfred_lists(valid_seen_tar) -> None:
    data = json.loads((valid_seen_tar.parent / "vocab.json").read_text())
    assert list(vocab.ALFRED_OBJECTS) == data["objects"]
    assert list(vocab.ALFRED_RECEPTACLES) == data["receptacles"]
    assert list(vocab.EXTRA_TARGETS) == data["extra_interaction_targets"]
    assert list(vocab.TASK_TYPES) == data["task_types"]


def test_subgoal_json_round_trip_keeps_extra_keys_out_of_the_value() -> None:
    subgoal = SubGoal("PutObject", "Apple", "Fridge")
    text = subgoal.to_json(episode="trial_T1:0", step=3)
    assert json.loads(text) == {"episode": "trial_T1:0", "step": 3, "action": "PutObject",
                                "object": "Apple", "receptacle": "Fridge"}
    assert SubGoal.from_json(text) == subgoal
    assert SubGoal.from_dict({"action": "Stop"}) == SubGoal("Stop", "empty", "empty")


@pytest.mark.parametrize("bad", [
    {"action": "Fly"}, {"action": "Navigate", "object": "Spaceship"},
    {"action": "PutObject", "object": "Apple", "receptacle": "Apple"}, {"action": 3}, [1, 2], "text",
])
def test_invalid_subgoals_raise_our_error(bad) -> None:
    with pytest.raises(InvalidInput):
        SubGoal.from_dict(bad)


def test_malformed_json_raises_our_error() -> None:
    with pytest.raises(InvalidInput, match="not valid JSON"):
        SubGoal.from_json("{action")


def test_subgoal_is_immutable() -> None:
    with pytest.raises(AttributeError):
        SubGoal("Stop").action = "Navigate"  # type: ignore[misc]


def test_history_string_leaves_out_empty_slots() -> None:
    history = [SubGoal("Navigate", "Fridge"), SubGoal("OpenObject", "Fridge"),
               SubGoal("PutObject", "Apple", "Fridge")]
    assert history_string(history) == "Navigate Fridge OpenObject Fridge PutObject Apple Fridge"
    assert history_string([]) == ""


def test_class_names_as_words() -> None:
    assert as_words("SaltShaker") == "salt shaker"
    assert as_words("AppleSliced") == "apple sliced"
    assert as_words("Fridge") == "fridge"
    history = [SubGoal("PickupObject", "SaltShaker"), SubGoal("PutObject", "SaltShaker", "SinkBasin")]
    assert history_string(history, words=True) == "pickup object salt shaker put object salt shaker sink basin"


def test_the_noted_refusals_outlive_a_navigate_and_end_with_an_interaction_carried_out():
    from hapfi_ros.subgoal import REFUSALS_READ, noted_refusals

    pickup, navigate = SubGoal("PickupObject", "Cloth"), SubGoal("Navigate", "BathtubBasin")
    notes = ()
    for _ in range(REFUSALS_READ + 2):  # walking between two basins, refused at each
        notes = noted_refusals(noted_refusals(notes, pickup, "not_here"), navigate, None)
    assert notes == ((pickup, "not_here"),) * REFUSALS_READ
    assert noted_refusals(notes, SubGoal("OpenObject", "Cabinet"), None) == ()
