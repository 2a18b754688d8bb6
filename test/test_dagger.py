"""DAgger: closed-loop states of a checkpoint labelled by the oracle, their history in batches, in training."""

import json

import numpy as np
import pytest
import torch

from hapfi_ros.closed_loop import CheckpointRollout
from hapfi_ros.paths import find_shipped_model
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.training.dagger import MAX_DISAGREEMENTS, collect
from hapfi_ros.training.dataset import StepSequence, make_batch

from .test_model import tiny_model, tiny_tokenizer
from .test_training import VISUAL_TINY, options


@pytest.fixture(scope="module")
def planner():
    torch.set_num_threads(1)
    return CheckpointRollout(str(find_shipped_model("hapfi-full")))


@pytest.fixture(scope="module")
def episodes(fixture_episodes):
    return fixture_episodes[:3]


def test_a_history_gives_the_subgoal_inputs_and_the_labels_the_targets() -> None:
    tokenizer = tiny_tokenizer()
    config = tiny_model("lang", tokenizer).config
    labels = [SubGoal("Navigate", "Fridge"), SubGoal("Navigate", "CounterTop"), SubGoal("PickupObject", "Apple")]
    history = [SubGoal("Navigate", "Cabinet"), SubGoal("PickupObject", "Apple"), SubGoal("Navigate", "CounterTop")]
    closed_loop = make_batch([StepSequence("a", "t", "take the apple", labels, history=history)], config, tokenizer)
    teacher_forced = make_batch([StepSequence("a", "t", "take the apple", history)], config, tokenizer)
    assert torch.equal(closed_loop.subgoal_ids, teacher_forced.subgoal_ids)
    assert closed_loop.targets.tolist() == [list(subgoal.indices) for subgoal in labels]
    assert not torch.equal(closed_loop.subgoal_ids, make_batch(
        [StepSequence("a", "t", "take the apple", labels)], config, tokenizer).subgoal_ids)
    with pytest.raises(ValueError, match="executed sub-goals"):
        StepSequence("a", "t", "x", labels, history=history[:2])


def test_collection_keeps_what_the_planner_saw_and_did_and_the_oracles_labels(planner, episodes, scenes) -> None:
    collection = collect(planner, episodes, seed=2, failure_rate=1.0, scene_objects=scenes)
    assert collection.episodes == len(collection.sequences) == 3 and 0 <= collection.cut <= 3
    assert collection.states == sum(len(sequence.subgoals) for sequence in collection.sequences) > 0
    for sequence, episode in zip(collection.sequences, episodes, strict=False):
        steps = len(sequence.subgoals)
        assert len(sequence.history) == len(sequence.recovery) == len(sequence.images) == len(sequence.detections)
        assert len(sequence.history) == steps
        assert sequence.images[0].shape == (112, 112, 3) and sequence.detections[0]["width"] == 112
        assert sequence.subgoals[0] == episode.subgoals[0] and not sequence.recovery[0]
    assert any(flag for sequence in collection.sequences for flag in sequence.recovery), "failures at rate 1"
    batch = make_batch(collection.sequences, planner.config, planner.tokenizer)
    assert batch.steps == collection.states and batch.rgb.shape[0] == collection.states
    again = collect(planner, episodes, seed=2, failure_rate=1.0, scene_objects=scenes)
    assert [s.subgoals for s in again.sequences] == [s.subgoals for s in collection.sequences]
    for sequence in collection.sequences:  # after MAX_DISAGREEMENTS steps in a row off the label, the label
        differs = [label != done for label, done in zip(sequence.subgoals, sequence.history, strict=True)]
        streaks = "".join("x" if flag else "." for flag in differs).split(".")
        assert max(len(streak) for streak in streaks) <= MAX_DISAGREEMENTS


class StuckPlanner:
    """Says PickupObject Apple at every step, whatever it sees."""

    name, uses_frames = "stuck", True

    def __init__(self, config) -> None:
        self.config = config

    def begin(self, episodes) -> None:
        pass

    def plan(self, indices, runs) -> list[SubGoal]:
        return [SubGoal("PickupObject", "Apple") for _ in indices]

    def executed(self, index, subgoal, success, reason="") -> None:
        pass


def test_a_planner_stuck_off_its_labels_is_taken_over_by_the_oracle_and_its_run_goes_on(planner, episodes,
                                                                                       scenes) -> None:
    collection = collect(StuckPlanner(planner.config), episodes, seed=2, scene_objects=scenes)
    assert len(collection.sequences) == len(episodes)
    for sequence, episode in zip(collection.sequences, episodes, strict=True):
        taken_over = [done for label, done in zip(sequence.subgoals, sequence.history, strict=True) if done == label]
        assert len(sequence.subgoals) > MAX_DISAGREEMENTS and taken_over, episode.episode_id
        assert taken_over[0] == episode.subgoals[0], "the label executed in the planner's place"


@pytest.mark.parametrize("episodes_, teacher, out, message", [
    (2, "", "new", "needs both"),
    (0, "shipped", "new", "needs both"),
    (2, "no/such/folder", "new", "not a checkpoint folder"),
    (2, "shipped", "shipped", "must not be --out"),
])
def test_closed_loop_options_are_checked_before_any_work(episodes_, teacher, out, message, tmp_path) -> None:
    from hapfi_ros.errors import InvalidInput
    from hapfi_ros.training.trainer import check_closed_loop

    shipped = str(find_shipped_model("hapfi-full"))
    chosen = {"shipped": shipped, "new": str(tmp_path / "new")}
    with pytest.raises(InvalidInput, match=message):
        check_closed_loop(options(chosen[out], closed_loop_episodes=episodes_,
                                  closed_loop_from=chosen.get(teacher, teacher)))


def test_added_sequences_follow_the_episodes_in_the_source_and_its_batches(episodes) -> None:
    from hapfi_ros.training.dataset import episode_batches
    from hapfi_ros.training.trainer import SequenceSource

    source = SequenceSource(episodes, rendered=False, image_size=28, failure_rate=0.0)
    added = StepSequence("closed", "t", "x", [SubGoal("Stop")] * 4, history=[SubGoal("Stop")] * 4)
    source.add([added])
    assert len(source) == len(episodes) + 1 and source.steps[-1] == 4
    assert [s.episode_id for s in source.sequences([len(episodes), 1], seed=0)] == [episodes[1].episode_id, "closed"]
    batches = episode_batches(len(source), source.steps, 8, None)
    assert sorted(index for batch in batches for index in batch) == list(range(len(episodes) + 1))


def test_training_appends_the_closed_loop_states_and_records_the_options(tmp_path, capsys) -> None:
    from hapfi_ros.model.checkpoint import load_checkpoint
    from hapfi_ros.training.trainer import train

    overrides = json.dumps({**json.loads(VISUAL_TINY), "freeze_rgb": True})
    train(options(tmp_path / "full", row="full", overrides=overrides, closed_loop_episodes=2,
                  closed_loop_from=str(find_shipped_model("hapfi-full"))))
    assert "closed loop: " in capsys.readouterr().out
    _, _, metadata = load_checkpoint(tmp_path / "full")
    training = metadata["training"]
    assert training["closed_loop_episodes"] == 2 and training["closed_loop_failure_rate"] == 0.5


def test_a_resumed_closed_loop_run_collects_the_same_states(tmp_path, monkeypatch) -> None:
    from hapfi_ros.training import trainer

    from .test_training import assert_same_weights

    closed_loop = dict(row="full", epochs=2, overrides=json.dumps({**json.loads(VISUAL_TINY), "freeze_rgb": True}),
                       closed_loop_episodes=2, closed_loop_from=str(find_shipped_model("hapfi-full")))
    trainer.train(options(tmp_path / "straight", **closed_loop))

    def interrupt(*_args) -> None:
        raise KeyboardInterrupt
    monkeypatch.setattr(trainer, "plot_log", interrupt)  # called after the epoch's state is saved
    with pytest.raises(KeyboardInterrupt):
        trainer.train(options(tmp_path / "resumed", **closed_loop))
    monkeypatch.undo()
    trainer.train(options(tmp_path / "resumed", resume=True, **closed_loop))
    assert_same_weights(tmp_path / "straight", tmp_path / "resumed", atol=1e-6, rtol=1e-5)


class RefusedFirstPlanner:
    """Says PickupObject Sofa (always refused: a sofa cannot be picked up) at its first step, then the expert plan."""

    name, uses_frames = "refused-first", True

    def __init__(self, config) -> None:
        self.config = config

    def begin(self, episodes) -> None:
        self.episodes, self.done, self.tried = list(episodes), [0] * len(episodes), [False] * len(episodes)

    def plan(self, indices, runs) -> list[SubGoal]:
        plans = []
        for index in indices:
            plans.append(SubGoal("PickupObject", "Sofa") if not self.tried[index]
                         else self.episodes[index].subgoals[self.done[index]])
            self.tried[index] = True
        return plans

    def executed(self, index, subgoal, success, reason="") -> None:
        self.done[index] += success and subgoal.object != "Sofa"


def test_a_refused_subgoal_is_overwritten_by_the_next_step_of_the_same_state(planner, episodes, scenes) -> None:
    collection = collect(RefusedFirstPlanner(planner.config), episodes, seed=2, failure_rate=0.0,
                         scene_objects=scenes)
    for sequence, episode in zip(collection.sequences, episodes, strict=True):
        assert SubGoal("PickupObject", "Sofa") not in sequence.history
        assert sequence.history == sequence.subgoals == episode.subgoals[:len(sequence.history)]
        assert len(sequence.images) == len(sequence.history)
    stuck = collect(StuckOnSofa(planner.config), episodes, seed=2, scene_objects=scenes)
    for sequence, episode in zip(stuck.sequences, episodes, strict=True):  # refused, overwritten, taken over
        assert sequence.history[0] == episode.subgoals[0]
        assert SubGoal("PickupObject", "Sofa") not in sequence.history[:-1]


class StuckOnSofa(RefusedFirstPlanner):
    """Says PickupObject Sofa at every step: refused every time."""

    def plan(self, indices, runs) -> list[SubGoal]:
        return [SubGoal("PickupObject", "Sofa") for _ in indices]


def test_collection_in_workers_is_the_collection_in_one_process(planner, episodes, scenes) -> None:
    """On one torch thread (workers fork only then: ``closed_loop.in_workers``) two processes collect what one does."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        alone = collect(planner, episodes, seed=2, failure_rate=1.0, scene_objects=scenes, batch_episodes=1)
        shared = collect(planner, episodes, seed=2, failure_rate=1.0, scene_objects=scenes, batch_episodes=1,
                         workers=2)
    finally:
        torch.set_num_threads(threads)
    assert (shared.episodes, shared.cut, shared.states) == (alone.episodes, alone.cut, alone.states)
    for mine, theirs in zip(shared.sequences, alone.sequences, strict=True):
        assert (mine.episode_id, mine.subgoals, mine.history, mine.recovery, mine.detections) == (
            theirs.episode_id, theirs.subgoals, theirs.history, theirs.recovery, theirs.detections)
        assert all(np.array_equal(a, b) for a, b in zip(mine.images, theirs.images, strict=True))


def test_kept_refused_states_carry_their_reasons_and_add_only_the_states_a_refusal_overwrote(planner, episodes,
                                                                                            scenes) -> None:
    from hapfi_ros.refusals import REFUSALS

    overwritten = collect(StuckPlanner(planner.config), episodes, seed=2, scene_objects=scenes)
    kept = collect(StuckPlanner(planner.config), episodes, seed=2, scene_objects=scenes, keep_refused=True)
    assert all(sequence.refusals is None for sequence in overwritten.sequences)
    refused = 0
    for short, full in zip(overwritten.sequences, kept.sequences, strict=True):
        assert full.refusals is not None and len(full.refusals) == len(full.subgoals)
        assert {reason for reason in full.refusals if reason is not None} <= set(REFUSALS)
        carried = [index for index, reason in enumerate(full.refusals) if reason is None]
        last = len(full.subgoals) - 1
        steps = carried if last in carried else [*carried, last]  # a refused last step is never overwritten
        assert [full.subgoals[index] for index in steps] == short.subgoals
        assert [full.history[index] for index in steps] == short.history
        refused += len(full.subgoals) - len(steps)
    assert refused > 0  # the stuck planner's pickups are refused
