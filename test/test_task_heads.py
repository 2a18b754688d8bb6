"""The training-only task heads (config ``aux_task_weight``): their targets from ALFRED's ``task_type`` and
``pddl_params``, their loss, and that with the weight 0 (the default) nothing changes."""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as functional
from safetensors.torch import load_file

from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.checkpoint import load_checkpoint
from hapfi_ros.model.heads import HEADS, TASK_FIELDS, task_loss
from hapfi_ros.training.dataset import from_episode, make_batch, task_targets
from hapfi_ros.training.prediction import StepModel, batch_logits
from hapfi_ros.training.trainer import train
from hapfi_ros.vocab import OBJECT_INDEX, TASK_TYPES

from .conftest import FIXTURE_ALFRED
from .test_model import tiny_model, tiny_tokenizer
from .test_training import TINY, options


def test_task_targets_are_the_class_indices_of_task_type_and_pddl_params() -> None:
    params = {"object_target": "apple", "parent_target": "CounterTop", "mrecep_target": "Plate",
              "toggle_target": "", "object_sliced": True}
    assert task_targets("pick_and_place_with_movable_recep", params) == [
        TASK_TYPES.index("pick_and_place_with_movable_recep"), OBJECT_INDEX["Apple"], OBJECT_INDEX["CounterTop"],
        OBJECT_INDEX["Plate"], OBJECT_INDEX["empty"], 1]
    look = task_targets("look_at_obj_in_light", {"object_target": "Book", "parent_target": "",
                                                 "toggle_target": "desklamp", "object_sliced": False})
    assert look == [TASK_TYPES.index("look_at_obj_in_light"), OBJECT_INDEX["Book"], OBJECT_INDEX["empty"],
                    OBJECT_INDEX["empty"], OBJECT_INDEX["DeskLamp"], 0]
    assert len(look) == len(TASK_FIELDS)
    with pytest.raises(InvalidInput):
        task_targets("pick_and_place_simple", {"object_target": "Unicorn", "parent_target": "Shelf"})
    with pytest.raises(InvalidInput):
        task_targets("make_coffee", {"object_target": "Mug"})


def test_batches_carry_task_targets_only_where_the_config_has_task_heads() -> None:
    tokenizer = tiny_tokenizer()
    episodes = load_episodes(FIXTURE_ALFRED, "train")[:4]
    sequences = [from_episode(episode) for episode in episodes]
    assert make_batch(sequences, tiny_model("lang", tokenizer).config, tokenizer).task_targets is None
    batch = make_batch(sequences, tiny_model("lang", tokenizer, aux_task_weight=0.5).config, tokenizer)
    assert batch.task_targets.tolist() == [task_targets(e.task_type, e.pddl_params) for e in episodes]


def test_task_loss_is_each_episodes_mean_cross_entropy_once_per_step() -> None:
    generator = torch.Generator().manual_seed(0)
    logits = {name: torch.randn(2, classes, generator=generator) for name, classes in TASK_FIELDS.items()}
    targets = torch.stack([torch.randint(0, classes, (2,), generator=generator) for classes in TASK_FIELDS.values()],
                          dim=1)
    episode_of_step = torch.tensor([0, 0, 0, 1])
    per_episode = [sum(functional.cross_entropy(logits[name][e:e + 1], targets[e:e + 1, column])
                       for column, name in enumerate(TASK_FIELDS)) / len(TASK_FIELDS) for e in range(2)]
    expected = (3 * per_episode[0] + per_episode[1]) / 4
    torch.testing.assert_close(task_loss(logits, targets, episode_of_step), expected)
    torch.testing.assert_close(task_loss(logits, targets, episode_of_step, normaliser=8.0), expected / 2)


def test_weight_zero_builds_no_task_heads_and_task_heads_change_no_other_parameter_or_logit() -> None:
    tokenizer = tiny_tokenizer()
    plain, auxiliary = tiny_model("lang", tokenizer), tiny_model("lang", tokenizer, aux_task_weight=0.5)
    assert plain.task_heads is None and not any(name.startswith("task_heads.") for name in plain.state_dict())
    with pytest.raises(InvalidInput):
        plain.task_logits(torch.zeros(1, 3, plain.config.text_width))
    shared = plain.state_dict()
    for name, value in auxiliary.state_dict().items():
        if not name.startswith("task_heads."):
            assert torch.equal(value, shared[name]), name
    batch = make_batch([from_episode(e) for e in load_episodes(FIXTURE_ALFRED, "train")[:3]], plain.config, tokenizer)
    with torch.no_grad():
        reference = batch_logits(plain, batch)
        stepped = StepModel(plain)(batch)
        with_tasks = StepModel(auxiliary)(batch)
    assert set(stepped) == set(HEADS) and set(with_tasks) == {*HEADS, *TASK_FIELDS}
    for name in HEADS:
        assert torch.equal(stepped[name], reference[name])
        torch.testing.assert_close(with_tasks[name], reference[name], atol=0, rtol=0)
    assert all(with_tasks[name].shape == (3, classes) for name, classes in TASK_FIELDS.items())


def test_training_with_task_heads_saves_the_planner_without_them(tmp_path) -> None:
    train(options(tmp_path / "plain"))
    train(options(tmp_path / "auxiliary", overrides=json.dumps({**json.loads(TINY), "aux_task_weight": 0.5})))
    plain, auxiliary = (load_file(str(tmp_path / name / "model.safetensors")) for name in ("plain", "auxiliary"))
    assert plain.keys() == auxiliary.keys()
    assert any(not torch.equal(plain[name], auxiliary[name]) for name in plain)  # the task loss trained the encoder
    config = json.loads((tmp_path / "auxiliary" / "config.json").read_text())
    assert config["aux_task_weight"] == 0.0 and config["metadata"]["aux_task_weight"] == 0.5
    model, _, _ = load_checkpoint(tmp_path / "auxiliary")
    assert model.task_heads is None
    log = [json.loads(line) for line in (tmp_path / "auxiliary" / "train_log.jsonl").read_text().splitlines()]
    assert log[0]["train_task_loss"] > 0
    assert "train_task_loss" not in json.loads((tmp_path / "plain" / "train_log.jsonl").read_text().splitlines()[0])
