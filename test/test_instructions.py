"""The step-by-step instructions as an extra input (``instructions: goal+steps``): ALFRED's high_descs kept in the
episode and its bag, the instruction topic's JSON form, the text the model reads, and a goal+steps checkpoint
getting the steps through the planning session. No ROS."""

from __future__ import annotations

import json
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

from hapfi_ros.alfred.bags import executable_episodes, iter_bag_messages, read_episode_bag, write_episode_bag
from hapfi_ros.alfred.synth import render_episode
from hapfi_ros.alfred.trajectories import Episode, episodes_from_trajectory, load_episodes
from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.checkpoint import load_checkpoint, save_checkpoint
from hapfi_ros.model.config import STEPS_INSTRUCTION_TOKENS, HAPFIConfig
from hapfi_ros.model.tokenizer import (
    STEPS_SEPARATOR,
    GoalOnlyWarning,
    encode_texts,
    instruction_text,
    train_tokenizer,
)
from hapfi_ros.planning_session import PlanningSession
from hapfi_ros.ros_io import Instruction, instruction_message, parse_instruction
from hapfi_ros.streaming import StreamingPlanner
from hapfi_ros.training.dataset import from_episode, from_synthetic, make_batch

from .conftest import FIXTURE_ALFRED
from .test_model import TEXTS, TINY, tiny_model

GOAL = "Put a chilled plate on the counter left of the sink."
STEPS = ("Turn left and walk to the counter.", "Pick up the plate.", "Cool the plate in the fridge.")


def fixture_trajectory() -> tuple[str, dict]:
    path = next((FIXTURE_ALFRED / "train").glob("*/*/traj_data.json"))
    return str(path), json.loads(path.read_text())


def steps_tokenizer():
    """The tiny tokenizer, trained also on goal+steps texts (as ``hapfi train`` trains it on what the row reads)."""
    return train_tokenizer([*TEXTS * 3, instruction_text(GOAL, STEPS, "goal+steps")] * 2, vocab_size=300)


def test_episodes_keep_high_descs_of_any_count_and_bad_ones_are_named():
    name, traj = fixture_trajectory()
    plan_steps = len(traj["plan"]["high_pddl"])
    traj["turk_annotations"]["anns"][0]["high_descs"] = [" Walk to the fridge. ", "", "Open it."]  # not one per step
    [episode, *_] = episodes_from_trajectory(traj, name, "train")
    assert episode.step_instructions == ("Walk to the fridge.", "Open it.") and plan_steps != 3
    assert Episode.from_metadata(json.loads(json.dumps(episode.metadata()))).step_instructions == \
        episode.step_instructions
    assert "step_instructions" not in load_episodes(FIXTURE_ALFRED, "train")[0].metadata()  # none: not written
    traj["turk_annotations"]["anns"][0]["high_descs"] = "Walk to the fridge."
    with pytest.raises(InvalidInput, match=r"anns\.0\.high_descs' must be a list of texts"):
        episodes_from_trajectory(traj, name, "train")
    with pytest.raises(InvalidInput, match="step_instructions must be a list of texts"):
        Episode.from_metadata({**episode.metadata(), "step_instructions": [1, 2]})


def test_instruction_message_plain_text_and_json_form():
    assert parse_instruction("  Slice the bread. ") == Instruction("Slice the bread.")
    assert parse_instruction(json.dumps({"goal": " Slice the bread.", "steps": ["Go to the counter.", " "]})) == \
        Instruction("Slice the bread.", ("Go to the counter.",))
    assert parse_instruction('{"goal": "Slice the bread."}') == Instruction("Slice the bread.")
    for goal, steps in ((GOAL, STEPS), (GOAL, ()), ("{curly} goal", ())):
        assert parse_instruction(instruction_message(goal, steps)) == Instruction(goal, steps)
    assert instruction_message(GOAL) == GOAL  # the plain form stays what every goal-only robot sends
    for bad, problem in (('{"goal": "x", "steps": ["a"', "not valid JSON"), ('{"goal": ""}', "goal must be"),
                         ('{"goal": "x", "steps": "a"}', "steps must be a list"),
                         ('{"goal": "x", "steps": [1]}', "steps must be a list"),
                         ('{"goal": "x", "step": ["a"]}', "unknown key"), ('{"steps": ["a"]}', "goal must be")):
        with pytest.raises(InvalidInput, match=problem):
            parse_instruction(bad)


def test_the_text_the_model_reads():
    assert instruction_text(GOAL, STEPS, "goal") == GOAL
    assert instruction_text(GOAL, STEPS, "goal+steps") == GOAL + STEPS_SEPARATOR + " ".join(STEPS)
    with pytest.warns(GoalOnlyWarning, match="plans from the goal alone"):
        assert instruction_text(GOAL, [" "], "goal+steps") == GOAL
    with pytest.raises(InvalidInput, match="goal or goal\\+steps"):
        instruction_text(GOAL, STEPS, "steps")
    tokenizer = steps_tokenizer()
    separator = tokenizer.encode(STEPS_SEPARATOR, add_special_tokens=False).ids
    assert len(separator) == 1 and tokenizer.id_to_token(separator[0]) == "|"  # one known token
    name, traj = fixture_trajectory()
    traj["turk_annotations"]["anns"][0]["high_descs"] = list(STEPS)
    sequence = from_episode(episodes_from_trajectory(traj, name, "train")[0])
    for instructions, text in (("goal", sequence.instruction),
                               ("goal+steps", instruction_text(sequence.instruction, STEPS, "goal+steps"))):
        config = tiny_model("lang", tokenizer, instructions=instructions, max_instruction_tokens=64).config
        ids, _ = encode_texts(tokenizer, [text], 64)
        batch = make_batch([sequence], config, tokenizer)
        assert np.array_equal(batch.instruction_ids.numpy(), ids[:, :batch.instruction_ids.shape[1]])
        assert int(batch.instruction_mask.sum()) == int((ids != 0).sum())


def test_configs_without_instructions_read_as_goal_and_bad_values_are_refused():
    data = HAPFIConfig(row="lang").to_dict()
    del data["instructions"]  # a checkpoint written before the option
    assert HAPFIConfig.from_dict(data).instructions == "goal"
    with pytest.raises(InvalidInput, match="unknown instructions"):
        HAPFIConfig(row="lang", instructions="steps")


def test_training_a_goal_steps_row_trains_its_tokenizer_on_what_it_reads(tmp_path):
    from hapfi_ros.training.trainer import TrainOptions, build_model

    name, traj = fixture_trajectory()
    for ann in traj["turk_annotations"]["anns"]:
        ann["high_descs"] = [*STEPS, "Walk to the sink."]  # "walk" twice: a word of the vocabulary
    episodes = episodes_from_trajectory(traj, name, "train")
    options = TrainOptions(alfred_dir="", out=str(tmp_path), instructions="goal+steps",
                           overrides='{"text_layers": 1, "text_width": 32, "text_heads": 2}')
    model, tokenizer, _ = build_model(options, episodes, "cpu")
    assert (model.config.instructions, model.config.max_instruction_tokens) == ("goal+steps", STEPS_INSTRUCTION_TOKENS)
    assert tokenizer.token_to_id("|") is not None and tokenizer.token_to_id("walk") is not None  # of the steps


def test_bags_carry_the_steps_on_the_instruction_topic_and_in_the_metadata(tmp_path):
    source = replace(load_episodes(FIXTURE_ALFRED, "valid_seen")[0], step_instructions=STEPS)
    rendered = render_episode(source, seed=2, size=48, failure_rate=0.0, scene_objects={})
    folder = write_episode_bag(tmp_path / "episode", rendered)
    [message] = [message.data for topic, _, message in iter_bag_messages(folder) if topic == "instruction"]
    assert parse_instruction(message) == Instruction(source.instruction, STEPS)
    read = read_episode_bag(folder)
    assert read.instruction == source.instruction and from_synthetic(read).step_instructions == STEPS
    assert executable_episodes([folder])[0][0].step_instructions == STEPS


def test_a_goal_steps_checkpoint_gets_the_steps_through_the_planning_session(tmp_path):
    tokenizer = steps_tokenizer()
    save_checkpoint(tmp_path / "steps", tiny_model("lang", tokenizer, instructions="goal+steps",
                                                   max_instruction_tokens=64), tokenizer, {})
    model, loaded_tokenizer, _ = load_checkpoint(tmp_path / "steps")
    assert model.config.instructions == "goal+steps"
    planner = StreamingPlanner(model, loaded_tokenizer)
    session = PlanningSession(planner, uses_vision=False, uses_boxes=False)
    [reply] = session.on_instruction(parse_instruction(instruction_message(GOAL, STEPS)), 0)
    assert reply["step"] == 0
    through_session = planner._instruction[0].copy()
    reference = StreamingPlanner(model, loaded_tokenizer)
    reference.reset(GOAL, STEPS)
    assert np.array_equal(through_session, reference._instruction[0])
    with pytest.warns(GoalOnlyWarning):
        reference.reset(GOAL)  # plain text: the goal alone, said so
    assert reference._instruction[0].shape[1] < through_session.shape[1]
    goal_only = StreamingPlanner(tiny_model("lang", tokenizer, max_instruction_tokens=64), tokenizer)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a goal row given steps ignores them, silently
        goal_only.reset(GOAL, STEPS)
        with_steps = goal_only._instruction[0]
        goal_only.reset(GOAL)
    assert np.array_equal(with_steps, goal_only._instruction[0])


def test_a_goal_steps_row_started_from_a_goal_row_keeps_its_tokenizer_and_its_text_positions(tmp_path, capsys):
    from hapfi_ros.training.trainer import TrainOptions, build_model

    tokenizer = steps_tokenizer()
    source = tiny_model("lang", tokenizer, max_instruction_tokens=16)
    save_checkpoint(tmp_path / "goal", source, tokenizer, {})
    episodes = episodes_from_trajectory(*reversed(fixture_trajectory()), "train")
    options = TrainOptions(alfred_dir="", out=str(tmp_path / "steps"), instructions="goal+steps",
                           init_from=str(tmp_path / "goal"),
                           overrides=json.dumps({**TINY, "max_instruction_tokens": 64}))
    model, kept, warm = build_model(options, episodes, "cpu")
    assert "its tokenizer is kept" in capsys.readouterr().out
    assert model.config.instructions == "goal+steps" and kept.to_str() == tokenizer.to_str()
    [name] = [name for name in model.state_dict() if name.endswith("position_embeddings.weight")]
    old, new = source.state_dict()[name], model.state_dict()[name]
    assert name in warm and len(new) > len(old) and torch.equal(new[:len(old)], old)
    assert not torch.equal(new[len(old):], torch.zeros_like(new[len(old):]))  # beyond: initialised, to learn
