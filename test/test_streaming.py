"""Streaming inference: the history buffer and StreamingPlanner against the batched forward."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tokenizers import Tokenizer

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import ROWS, preset_config
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.heads import HEADS, decode, decode_avoiding, ranked_candidates, subgoal_of
from hapfi_ros.model.inputs import box_mask, image_input
from hapfi_ros.model.tokenizer import encode_texts
from hapfi_ros.paths import find_shipped_model
from hapfi_ros.refusals import REFUSALS
from hapfi_ros.streaming import HistoryBuffer, HistoryTokens, PlannerInput, Prediction, StreamingPlanner, step_together
from hapfi_ros.subgoal import SubGoal, history_string
from hapfi_ros.vocab import ACTIONS, OBJECTS, RECEPTACLES

from .test_model import TEXTS, tiny_model, tiny_tokenizer

torch.set_num_threads(1)

EPISODE = [SubGoal("Navigate", "CounterTop"), SubGoal("PickupObject", "Apple"), SubGoal("Navigate", "Fridge"),
           SubGoal("OpenObject", "Fridge"), SubGoal("PutObject", "Apple", "Fridge"), SubGoal("Stop")]


def episode_frames(count: int, seed: int = 0):
    """Camera images (H, W, 3) uint8 and detections JSON for ``count`` steps."""
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 256, (60, 80, 3), dtype=np.uint8) for _ in range(count)]
    detections = [[{"label": str(rng.choice(["Apple", "Fridge", "CounterTop", "Mug"])),
                    "score": float(rng.uniform(0.3, 1.0)),
                    "bbox": [float(x) for x in sorted(rng.uniform(0, 80, 2))] + [0.0, 0.0]}
                   for _ in range(3)] for _ in range(count)]
    for frame in detections:      # y range for each box
        for detection in frame:
            y0, y1 = sorted(rng.uniform(0, 60, 2))
            detection["bbox"] = [detection["bbox"][0], y0, detection["bbox"][1], y1]
    return images, detections


def batched_logits(model: HAPFI, tokenizer, instruction: str, images, detections, history_length: int,
                   score_threshold: float = 0.0) -> dict[str, np.ndarray]:
    """Teacher-forced logits for every step of one episode with one forward (as training does)."""
    config = model.config
    steps = len(images)
    ids, mask = map(torch.from_numpy, encode_texts(tokenizer, [instruction] * steps, config.max_instruction_tokens))
    histories = [history_string(EPISODE[:step], config.subgoal_words) for step in range(steps)]
    subgoal_ids, subgoal_mask = map(torch.from_numpy, encode_texts(tokenizer, histories, config.max_subgoal_tokens,
                                                                   keep="end"))
    current = history = counts = None
    with torch.no_grad():
        if config.uses_vision:
            rgb = torch.from_numpy(np.stack([image_input(image, config.image_size) for image in images]))
            boxes = torch.from_numpy(np.stack([box_mask(frame, 80, 60, config.image_size, score_threshold)
                                               for frame in detections]))
            current = model.encode_frames(rgb, boxes)
            history, counts = HAPFI.history_means(current, history_length)
        logits = model(ids, mask, subgoal_ids, subgoal_mask, current, history, counts)
    return {name: value.numpy() for name, value in logits.items()}


@pytest.mark.parametrize(("row", "subgoal_words"), [(row, False) for row in ROWS] + [("lang", True)])
def test_streaming_steps_match_the_batched_forward(row, subgoal_words):
    tokenizer = tiny_tokenizer()
    model = tiny_model(row, tokenizer, subgoal_words=subgoal_words)
    images, detections = episode_frames(len(EPISODE))
    expected = batched_logits(model, tokenizer, TEXTS[2], images, detections, history_length=2,
                              score_threshold=0.5)
    planner = StreamingPlanner(model, tokenizer, history_length=2, score_threshold=0.5)
    planner.reset(TEXTS[2])
    for step, (image, frame) in enumerate(zip(images, detections, strict=True)):
        prediction = planner.step(image, frame)
        for name in HEADS:
            assert np.allclose(prediction.logits[name], expected[name][step], atol=1e-5), (step, name)
        assert prediction.subgoal == Prediction.from_logits(expected, step).subgoal
        planner.executed(EPISODE[step])
    assert planner.steps == len(EPISODE)
    assert len(planner.buffer) == (2 if model.config.uses_visual_history else 0)


def test_streaming_encodes_one_frame_per_step():
    tokenizer = tiny_tokenizer()
    model = tiny_model("full", tokenizer)
    encoded: list[int] = []
    model.rgb.register_forward_hook(lambda module, args, output: encoded.append(args[0].shape[0]))
    planner = StreamingPlanner(model, tokenizer, history_length=4)
    planner.reset(TEXTS[0])
    for image, frame in zip(*episode_frames(6), strict=True):
        planner.step(image, frame)
    assert encoded == [1] * 6


def test_reset_starts_a_fresh_episode():
    tokenizer = tiny_tokenizer()
    model = tiny_model("full", tokenizer)
    images, detections = episode_frames(3)
    planner = StreamingPlanner(model, tokenizer)
    planner.reset(TEXTS[1])
    first = planner.step(images[0], detections[0])
    planner.executed(EPISODE[0])
    second = planner.step(images[1], detections[1])
    assert not np.allclose(first.logits["object"], second.logits["object"])
    planner.reset(TEXTS[1])
    assert planner.steps == 0 and len(planner.buffer) == 0 and planner.buffer.subgoals == ()
    again = planner.step(images[0], detections[0])
    assert all(np.allclose(first.logits[name], again.logits[name], atol=1e-6) for name in HEADS)


def test_prediction_is_the_argmax_with_its_probability():
    logits = {"action": np.array([[0.0, 3.0] + [0.0] * 7], np.float32),
              "object": np.zeros((1, len(OBJECTS)), np.float32),
              "receptacle": np.zeros((1, len(RECEPTACLES)), np.float32)}
    logits["object"][0, 2], logits["receptacle"][0, 16] = 5.0, 1.0
    prediction = Prediction.from_logits(logits)
    assert prediction.subgoal == SubGoal(ACTIONS[1], OBJECTS[2], RECEPTACLES[16])
    expected = float(torch.softmax(torch.from_numpy(logits["action"][0]), 0)[1])
    assert prediction.scores["action"] == pytest.approx(expected)
    assert set(prediction.scores) == set(HEADS) and all(0 < p <= 1 for p in prediction.scores.values())


def test_history_buffer_keeps_the_last_l_frames():
    buffer = HistoryBuffer(history_length=3)
    assert buffer.frame_mean() == (None, 0)
    frames = [np.full((2, 2), float(value), dtype=np.float32) for value in (1, 2, 3, 10, 20)]
    for count, frame in enumerate(frames, start=1):
        buffer.add_frame(frame)
        mean, kept = buffer.frame_mean()
        assert kept == min(count, 3) and len(buffer) == kept and mean.dtype == np.float64
        assert np.allclose(mean, np.stack(frames[max(0, count - 3):count]).mean(0))
    buffer.add_subgoal(EPISODE[0])
    assert buffer.subgoals == (EPISODE[0],)
    buffer.clear()
    assert buffer.frame_mean() == (None, 0) and buffer.subgoals == ()
    with pytest.raises(InvalidInput):
        HistoryBuffer(0)


def test_history_length_is_a_runtime_choice():
    tokenizer = tiny_tokenizer()
    model = tiny_model("rgb-history", tokenizer, history_length=3)
    assert StreamingPlanner(model, tokenizer).history_length == 3
    images, detections = episode_frames(5)
    results = {}
    for length in (1, 4):
        planner = StreamingPlanner(model, tokenizer, history_length=length)
        planner.reset(TEXTS[3])
        for step, image in enumerate(images):
            prediction = planner.step(image)
            planner.executed(EPISODE[step])
        results[length] = prediction.logits["object"]
        expected = batched_logits(model, tokenizer, TEXTS[3], images, detections, history_length=length)
        assert np.allclose(results[length], expected["object"][-1], atol=1e-5)
    assert not np.allclose(results[1], results[4])


def test_planner_errors_are_clear():
    tokenizer = tiny_tokenizer()
    model = tiny_model("full", tokenizer)
    planner = StreamingPlanner(model, tokenizer)
    image, detections = episode_frames(1)
    with pytest.raises(InvalidInput, match="reset"):
        planner.step(image[0], detections[0])
    with pytest.raises(InvalidInput, match="instruction is empty"):
        planner.reset("  ")
    planner.reset(TEXTS[0])
    with pytest.raises(InvalidInput, match="camera image"):
        planner.step(None, detections[0])
    with pytest.raises(InvalidInput, match="detections"):
        planner.step(image[0])
    # detections in another resolution than the image: width and height say which
    small = [{"label": "Apple", "score": 1.0, "bbox": [0, 0, 40, 30]}]
    scaled = planner._frame_inputs(image[0], small, 40, 30)[1]
    assert bool((scaled == scaled[0, 0, 0]).all()) and int(scaled[0, 0, 0]) > 0
    # lang row: no frames needed at all
    lang = StreamingPlanner(tiny_model("lang", tokenizer), tokenizer)
    lang.reset(TEXTS[0])
    assert isinstance(lang.step().subgoal, SubGoal)


def test_paper_preset_builds_and_runs_a_step():
    tokenizer = tiny_tokenizer()
    torch.manual_seed(0)
    model = HAPFI(preset_config("paper", "full", text_vocab_size=tokenizer.get_vocab_size()))
    assert model.config.num_patches == 196 and model.rgb.vit.config.hidden_size == 768
    planner = StreamingPlanner(model, tokenizer)
    planner.reset(TEXTS[0])
    image, detections = episode_frames(1)
    prediction = planner.step(image[0], detections[0])
    assert {name: tuple(t.shape) for name, t in prediction.logits.items()} == {
        "action": (9,), "object": (len(OBJECTS),), "receptacle": (38,)}
    assert len(planner.buffer) == 1


def test_history_buffer_withdraws_its_last_frame_exactly():
    buffer = HistoryBuffer(history_length=3)
    buffer.withdraw_frame()  # nothing added: nothing to undo
    frames = [np.full((2, 2), float(value), dtype=np.float32) for value in (1, 2, 3, 10)]
    for frame in frames[:3]:
        buffer.add_frame(frame)
    before = buffer.frame_mean()
    buffer.add_frame(frames[3])  # evicts the first
    buffer.withdraw_frame()
    after = buffer.frame_mean()
    assert np.array_equal(before[0], after[0]) and before[1] == after[1] == len(buffer) == 3
    buffer.withdraw_frame()  # only the last add is undone
    assert np.array_equal(buffer.frame_mean()[0], before[0])


def test_candidates_are_the_top_three_per_head_ranked_by_summed_log_probability():
    rng = np.random.default_rng(0)
    logits = {"action": rng.standard_normal(len(ACTIONS), dtype=np.float32),
              "object": rng.standard_normal(len(OBJECTS), dtype=np.float32),
              "receptacle": rng.standard_normal(len(RECEPTACLES), dtype=np.float32)}
    candidates = ranked_candidates(logits)
    log_probs = [torch.log_softmax(torch.from_numpy(logits[name]).double(), -1) for name in HEADS]
    totals = [sum(float(log_probs[head][index]) for head, index in enumerate(triple)) for triple in candidates]
    assert len(set(candidates)) == 27 and totals == sorted(totals, reverse=True)
    best = decode({name: value[None] for name, value in logits.items()})[0]
    assert subgoal_of(candidates[0]) == best == decode_avoiding(logits, set())
    assert decode_avoiding(logits, {best}) == subgoal_of(candidates[1])
    assert decode_avoiding(logits, {subgoal_of(triple) for triple in candidates}) == best  # all refused


def test_a_refused_subgoal_is_avoided_and_leaves_no_history():
    tokenizer = tiny_tokenizer()
    model = tiny_model("full", tokenizer)
    images, detections = episode_frames(2)
    planner, control = StreamingPlanner(model, tokenizer), StreamingPlanner(model, tokenizer)
    for each in (planner, control):
        each.reset(TEXTS[1])
    first = planner.step(images[0], detections[0])
    planner.executed(first.subgoal, success=False)
    assert planner.refused == {first.subgoal} and planner.buffer.subgoals == () and len(planner.buffer) == 0
    again = planner.step(images[0], detections[0])  # the world did not change: the same frame
    assert again.subgoal != first.subgoal
    assert all(np.array_equal(again.logits[name], first.logits[name]) for name in HEADS)
    assert again.subgoal == decode_avoiding(again.logits, {first.subgoal})
    assert again.scores == pytest.approx({name: float(torch.softmax(torch.from_numpy(again.logits[name]), -1)[index])
                                          for name, index in zip(HEADS, again.subgoal.indices, strict=True)})
    planner.executed(again.subgoal)
    assert planner.refused == set() and planner.buffer.subgoals == (again.subgoal,) and len(planner.buffer) == 1
    # the refusal left nothing behind: the same as a planner that was never refused, bit for bit
    control.step(images[0], detections[0])
    control.executed(again.subgoal)
    after, expected = planner.step(images[1], detections[1]), control.step(images[1], detections[1])
    assert after.subgoal == expected.subgoal and after.scores == expected.scores
    assert all(np.array_equal(after.logits[name], expected.logits[name]) for name in HEADS)
    planner.executed(after.subgoal, success=False)
    planner.reset(TEXTS[1])
    assert planner.refused == set()


def test_step_together_avoids_each_planners_refused_subgoals():
    tokenizer = tiny_tokenizer()
    model = tiny_model("full", tokenizer)
    images, detections = episode_frames(1)
    planners = [StreamingPlanner(model, tokenizer) for _ in range(2)]
    for planner in planners:
        planner.reset(TEXTS[0])
    frames = [PlannerInput(images[0], detections[0]), PlannerInput(images[0], detections[0])]
    first = step_together(planners, frames)
    planners[0].executed(first[0].subgoal, success=False)
    planners[1].executed(first[1].subgoal)
    together = step_together(planners, frames)
    alone = [Prediction.from_logits({name: value[None] for name, value in prediction.logits.items()}, 0,
                                    planner.refused) for prediction, planner in zip(together, planners, strict=True)]
    assert together[0].subgoal != first[0].subgoal
    assert [p.subgoal for p in together] == [p.subgoal for p in alone]


@pytest.mark.parametrize("refusal_input", [False, True])
def test_a_sequence_with_refused_steps_trains_on_what_the_streaming_planner_sees(refusal_input):
    """A closed-loop sequence whose refused steps are kept (``StepSequence.refusals``): ``make_batch`` and
    ``batch_logits`` give every step the logits StreamingPlanner gives when the same sub-goals are reported
    refused with the same reasons (the refused sub-goal out of S_<n, its frame out of O_<n, the reasons read
    after the history where the config says)."""
    from hapfi_ros.training.dataset import StepSequence, make_batch
    from hapfi_ros.training.prediction import batch_logits

    tokenizer = tiny_tokenizer()
    model = tiny_model("full", tokenizer, refusal_input=refusal_input)
    executed = [SubGoal("Navigate", "CounterTop"), SubGoal("PickupObject", "Apple"), SubGoal("PickupObject", "Mug"),
                SubGoal("Navigate", "Fridge"), SubGoal("OpenObject", "Fridge"), SubGoal("Stop")]
    refusals = [None, "not_here", "hand_full", None, None, None]
    images, detections = episode_frames(len(executed))
    sequence = StepSequence("e", "t", TEXTS[2], EPISODE, images=images, history=executed, refusals=refusals,
                            detections=[{"detections": frame, "width": 80, "height": 60} for frame in detections])
    with torch.no_grad():
        expected = batch_logits(model, make_batch([sequence], model.config, tokenizer), history_length=2)
    planner = StreamingPlanner(model, tokenizer, history_length=2)
    planner.reset(TEXTS[2])
    for step, (image, frame) in enumerate(zip(images, detections, strict=True)):
        prediction = planner.step(image, frame)
        for name in HEADS:
            assert np.allclose(prediction.logits[name], expected[name][step], atol=1e-5), (step, name)
        planner.executed(executed[step], refusals[step] is None, refusals[step] or "")
    assert len(planner.buffer) == 2 and planner.buffer.subgoals == (executed[0], *executed[3:])


@pytest.mark.parametrize("words", [False, True])
def test_history_tokens_are_the_history_strings_tokens(words):
    """The planner tokenizes each sub-goal and refusal once (HistoryTokens): its ids equal encode_texts of the
    history string, cut at the same place, for random histories with refusals, on the shipped tokenizer."""
    tokenizer = Tokenizer.from_file(str(find_shipped_model("hapfi-full") / "tokenizer.json"))
    rng = np.random.default_rng(3)
    objects, receptacles = [o for o in OBJECTS if o != "empty"], [r for r in RECEPTACLES if r != "empty"]
    cached = HistoryTokens(tokenizer, words)
    histories = []
    for _ in range(40):
        subgoals = [SubGoal(str(rng.choice(ACTIONS)), str(rng.choice(objects)),
                            str(rng.choice(receptacles)) if rng.random() < 0.3 else "empty")
                    for _ in range(int(rng.integers(0, 70)))]
        refusals = [(subgoal, str(rng.choice(REFUSALS))) for subgoal in subgoals[:int(rng.integers(0, 4))]]
        histories.append((subgoals, refusals))
    for max_tokens in (12, 64):
        ids, mask = cached.encode(histories, max_tokens)
        texts = [history_string(subgoals, words, refusals) for subgoals, refusals in histories]
        expected_ids, expected_mask = encode_texts(tokenizer, texts, max_tokens, keep="end")
        np.testing.assert_array_equal(ids, expected_ids)
        np.testing.assert_array_equal(mask, expected_mask)
