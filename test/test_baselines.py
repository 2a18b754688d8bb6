"""Template planners (FILM's templates, navigation insertion, index alignment), the instruction
classifier's save/load round trip, and ``hapfi evaluate`` / ``hapfi train-baseline`` end to end."""

from __future__ import annotations

import json

import pytest

from hapfi_ros import cli
from hapfi_ros.alfred.goals import TaskArguments
from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.evaluation.metrics import evaluate_planner
from hapfi_ros.paths import find_shipped_model
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.training.baselines import (
    FilmPlanner,
    OracleTemplatePlanner,
    add_target,
    align_by_index,
    align_with_history,
    decode_arguments,
    film_interactions,
    insert_navigation,
    next_after_history,
    template_plan,
    template_position,
)
from hapfi_ros.training.instruction_classifier import InstructionClassifier, episode_labels, train_classifier

from .conftest import FIXTURE_ALFRED

#: valid_seen trajectories whose ground truth is exactly FILM's template with navigation inserted.
EXACT = {
    "pick_and_place_simple": "trial_T20190908_050633_745514",
    "pick_two_obj_and_place": "trial_T20190907_165826_194855",
    "pick_and_place_with_movable_recep": "trial_T20190908_233553_192059",
    "look_at_obj_in_light": "trial_T20190908_083541_210340",
}
#: valid_seen trajectories whose interactions are exactly FILM's (the Navigate steps differ, see below).
SAME_INTERACTIONS = {
    "pick_clean_then_place_in_recep": "trial_T20190909_105559_983897",
    "pick_cool_then_place_in_recep": "trial_T20190906_195943_081289",
    "pick_heat_then_place_in_recep": "trial_T20190907_060234_011675",
    "sliced heat": "trial_T20190907_232225_725376",
}


@pytest.fixture(scope="module")
def valid_seen(valid_seen_tar) -> dict[str, list]:
    by_trial = {}
    for convention in ("object", "location"):
        for episode in load_episodes(valid_seen_tar, "valid_seen", convention):
            if episode.annotation_index == 0:
                by_trial.setdefault(episode.episode_id.split(":")[0], {})[convention] = episode
    return by_trial


@pytest.mark.parametrize("task_type", sorted(EXACT))
def test_templates_reproduce_alfred_where_the_data_agrees(valid_seen, task_type: str) -> None:
    episode = valid_seen[EXACT[task_type]]["object"]
    assert episode.task_type == task_type
    for alignment in ("history", "index"):
        assert OracleTemplatePlanner(alignment).predict_episode(episode) == episode.subgoals


def test_history_alignment_costs_a_deviation_one_step_and_index_alignment_every_later_one() -> None:
    """The data takes the apple out of the fridge without the Navigate that FILM's rule inserts: that
    step is wrong under history alignment, and every later step under index alignment."""
    arguments = TaskArguments("pick_cool_then_place_in_recep", "Apple", "CounterTop")
    fridge = [SubGoal("OpenObject", "Fridge"), SubGoal("PutObject", "Apple", "Fridge"),
              SubGoal("CloseObject", "Fridge")]
    truth = [SubGoal("Navigate", "Apple"), SubGoal("PickupObject", "Apple"), SubGoal("Navigate", "Fridge"), *fridge,
             SubGoal("OpenObject", "Fridge"), SubGoal("PickupObject", "Apple"), SubGoal("CloseObject", "Fridge"),
             SubGoal("Navigate", "CounterTop"), SubGoal("PutObject", "Apple", "CounterTop"), SubGoal("Stop")]
    by_history = align_with_history(film_interactions(arguments), truth)
    by_index = align_by_index(template_plan(arguments), len(truth))
    assert [index for index, (guess, right) in enumerate(zip(by_history, truth, strict=True)) if guess != right] == [7]
    assert by_history[7] == SubGoal("Navigate", "Apple")
    assert [index for index, (guess, right) in enumerate(zip(by_index, truth, strict=True)) if guess != right] \
        == list(range(7, len(truth)))   # the Stop too: the plan is one step longer


def test_template_position_matches_in_order_and_takes_a_same_action_stand_in() -> None:
    interactions = film_interactions(TaskArguments("pick_two_obj_and_place", "Mug", "Shelf"))
    pickup, put = SubGoal("PickupObject", "Mug"), SubGoal("PutObject", "Mug", "Shelf")
    assert template_position(interactions, []) == 0
    assert template_position(interactions, [SubGoal("Navigate", "Mug"), pickup]) == 1
    assert template_position(interactions, [pickup, put, pickup]) == 3
    assert template_position(interactions, [SubGoal("PickupObject", "Cup")]) == 1   # a stand-in for the Mug
    assert template_position(interactions, [SubGoal("SliceObject", "Mug")]) == 0    # not in the template
    # An interaction the template has only far ahead does not jump the position past everything between.
    clean = film_interactions(TaskArguments("pick_clean_then_place_in_recep", "Cloth", "Cabinet"))
    assert clean[-3] == SubGoal("OpenObject", "Cabinet")
    assert template_position(clean, [SubGoal("OpenObject", "Cabinet"), SubGoal("PickupObject", "Cloth")]) == 1
    assert next_after_history(interactions, [pickup, put, pickup, put]) == SubGoal("Stop")
    assert next_after_history(interactions, [pickup]) == SubGoal("Navigate", "Shelf")
    # Under ``location`` the Navigate names the place: the interaction follows it whatever it names.
    assert next_after_history(interactions, [SubGoal("Navigate", "CounterTop")]) == pickup
    # The agent is still where the last Navigate took it: a Put there needs no new Navigate.
    at_shelf = [SubGoal("Navigate", "Shelf"), SubGoal("PickupObject", "Mug")]
    assert next_after_history(interactions, at_shelf) == put


@pytest.mark.parametrize("case", sorted(SAME_INTERACTIONS))
def test_clean_heat_cool_interactions_match_and_extra_navigation_is_the_documented_one(valid_seen, case) -> None:
    episode = valid_seen[SAME_INTERACTIONS[case]]["object"]
    arguments = OracleTemplatePlanner().arguments(episode)
    truth = episode.subgoals
    assert film_interactions(arguments) == [s for s in truth if s.action not in ("Navigate", "Stop")]
    plan = template_plan(arguments)
    # The ground truth is the plan minus the Navigate steps the data does not have.
    extra = list(plan)
    for subgoal in truth:
        extra.remove(subgoal)
    assert all(subgoal.action == "Navigate" for subgoal in extra)
    if episode.task_type == "pick_clean_then_place_in_recep":
        assert SubGoal("Navigate", "Faucet") in extra
    obj = arguments.object_target + ("Sliced" if arguments.sliced else "")
    assert SubGoal("Navigate", obj) in extra   # the re-pickup: FILM's rule navigates, the data does not


def test_sliced_template_prefix_and_add_target() -> None:
    plan = film_interactions(TaskArguments("pick_and_place_simple", "Apple", "Fridge", sliced=True))
    assert [s.words() for s in plan] == [
        "PickupObject Knife", "SliceObject Apple", "PutObject Knife SinkBasin", "PickupObject AppleSliced",
        "OpenObject Fridge", "PutObject AppleSliced Fridge", "CloseObject Fridge"]
    assert add_target("Sink", "Mug") == [SubGoal("PutObject", "Mug", "SinkBasin")]
    assert add_target("Bathtub", "Cloth") == [SubGoal("PutObject", "Cloth", "BathtubBasin")]
    assert len(add_target("Box", "CD")) == 1   # Box opens in ALFRED, but not in FILM's add_target


def test_navigation_goes_to_a_puts_receptacle_and_is_not_repeated() -> None:
    plan = insert_navigation([SubGoal("PickupObject", "Apple"), SubGoal("OpenObject", "Fridge"),
                              SubGoal("PutObject", "Apple", "Fridge"), SubGoal("CloseObject", "Fridge")])
    assert [s.words() for s in plan] == ["Navigate Apple", "PickupObject Apple", "Navigate Fridge",
                                         "OpenObject Fridge", "PutObject Apple Fridge", "CloseObject Fridge"]


def test_index_alignment_with_stop_past_the_end() -> None:
    plan = [SubGoal("Navigate", "Apple"), SubGoal("PickupObject", "Apple"), SubGoal("Stop")]
    assert align_by_index(plan, 5) == [*plan, SubGoal("Stop"), SubGoal("Stop")]
    assert align_by_index(plan, 2) == plan[:2]


def test_both_navigate_conventions(valid_seen) -> None:
    """The same template plan: right under ``object``, its Navigate steps miss under ``location``."""
    episodes = valid_seen[EXACT["pick_and_place_simple"]]
    summaries = {convention: evaluate_planner(OracleTemplatePlanner(), [episode], progress=False).summary("v")
                 for convention, episode in episodes.items()}
    assert summaries["object"]["total"] == 100.0
    location = summaries["location"]
    assert location["per_step_kind"]["interaction"]["errors"] == 0
    navigations = [s for s in episodes["location"].subgoals if s.action == "Navigate"]
    kinds = location["per_step_kind"]
    wrong = kinds["first_navigate"]["errors"] + kinds["later_navigate"]["errors"]
    object_targets = [s for s in episodes["object"].subgoals if s.action == "Navigate"]
    assert wrong == sum(a != b for a, b in zip(navigations, object_targets, strict=True)) > 0


def test_decode_arguments_uses_what_the_task_needs() -> None:
    probabilities = {
        "task_type": {"pick_and_place_with_movable_recep": 0.6, "look_at_obj_in_light": 0.4},
        "object_target": {"Mug": 0.7, "Apple": 0.3},
        "parent_target": {"empty": 0.8, "Desk": 0.2},
        "mrecep_target": {"empty": 0.9, "Bowl": 0.1},
        "object_sliced": {"true": 0.9, "false": 0.1},
    }
    assert decode_arguments(probabilities) == TaskArguments("pick_and_place_with_movable_recep", "Mug", "Desk", "Bowl")
    probabilities["task_type"] = {"look_at_obj_in_light": 1.0}
    probabilities["object_target"] = {"Apple": 1.0}
    assert decode_arguments(probabilities) == TaskArguments("look_at_obj_in_light", "Apple", sliced=True)


@pytest.fixture(scope="module")
def tiny_classifier(tmp_path_factory):
    import torch

    torch.set_num_threads(1)
    episodes = load_episodes(FIXTURE_ALFRED, "train")
    model, record = train_classifier(episodes, epochs=2, seed=1, holdout_fraction=0.0, min_count=1, log=lambda _: None)
    folder = tmp_path_factory.mktemp("classifier")
    model.save(folder, training=record)
    return model, folder, episodes


def test_classifier_save_load_round_trip(tiny_classifier) -> None:
    model, folder, episodes = tiny_classifier
    loaded = InstructionClassifier.load(folder)
    texts = [episode.instruction for episode in episodes] + ["a sentence with no known word qqq"]
    assert loaded.predict(texts) == model.predict(texts)
    assert loaded.labels == model.labels and loaded.vocabulary == model.vocabulary
    assert set(loaded.labels["task_type"]) == {episode_labels(e)["task_type"] for e in episodes}
    assert not any(path.suffix in (".pt", ".pkl", ".bin") for path in folder.iterdir())


def test_classifier_load_errors(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="train-baseline"):
        InstructionClassifier.load(tmp_path)


def test_cli_evaluate_json_last_line(capsys, tiny_classifier) -> None:
    _, folder, _ = tiny_classifier
    assert cli.main(["evaluate", "--planner", "oracle-template", "--alfred-dir", str(FIXTURE_ALFRED),
                     "--split", "train", "--navigate-target", "object", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    result = json.loads(out[-1])
    assert result["planner"] == "oracle-template" and result["navigate_target"] == "object"
    assert result["steps"] > 0 and 0.0 <= result["total"] <= 100.0
    assert set(result["per_step_kind"]) == {"first_navigate", "later_navigate", "interaction", "stop", "recovery"}
    assert any(line.startswith("oracle-template (history-aligned) |") for line in out)
    assert result["alignment"] == "history"
    assert cli.main(["evaluate", "--planner", "oracle-template", "--alignment", "index", "--alfred-dir",
                     str(FIXTURE_ALFRED), "--split", "train", "--navigate-target", "object", "--json"]) == 0
    indexed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert indexed["alignment"] == "index" and indexed["steps"] == result["steps"]
    assert indexed["total"] <= result["total"]
    assert cli.main(["evaluate", "--planner", "film", "--classifier", str(folder), "--alfred-dir",
                     str(FIXTURE_ALFRED), "--split", "train", "--limit", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["planner"] == "film" and result["episodes"] == 3 and result["classifier"] == str(folder)


def test_cli_errors_are_one_line(capsys, tmp_path) -> None:
    assert cli.main(["evaluate", "--planner", "oracle-template", "--alfred-dir", str(FIXTURE_ALFRED),
                     "--limit", "0"]) == 2
    assert "--limit must be at least 1" in capsys.readouterr().err
    assert cli.main(["evaluate", "--planner", "film", "--classifier", str(tmp_path), "--alfred-dir",
                     str(FIXTURE_ALFRED)]) == 2
    assert "train-baseline" in capsys.readouterr().err
    assert cli.main(["evaluate", "--checkpoint", "models/hapfi-lang", "--alignment", "index", "--alfred-dir",
                     str(FIXTURE_ALFRED)]) == 2
    assert "--alignment applies to the template planners" in capsys.readouterr().err


def test_cli_train_baseline(capsys, tmp_path) -> None:
    out = tmp_path / "classifier"
    assert cli.main(["train-baseline", "--alfred-dir", str(FIXTURE_ALFRED), "--out", str(out), "--epochs", "1",
                     "--holdout", "0.3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["epochs"] == 1 and result["held_out_episodes"] > 0
    assert json.loads((out / "config.json").read_text())["training"]["split"] == "train"


def test_shipped_classifier_is_found_and_loads() -> None:
    folder = find_shipped_model("film-classifier")
    planner = FilmPlanner()
    assert planner.classifier_folder == folder
    assert decode_arguments(planner.classifier.predict(["Put a washed apple in the fridge."])[0]).task_type \
        == "pick_clean_then_place_in_recep"
    with pytest.raises(FileNotFoundError, match="no-such-model"):
        find_shipped_model("no-such-model")
