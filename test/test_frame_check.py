"""The frame check: which rows may have one, frames failing it read as the black frame, fitting it, and a
checked checkpoint's round trip."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.checkpoint import load_checkpoint, save_checkpoint
from hapfi_ros.model.config import preset_config
from hapfi_ros.model.frame_check import FrameCheck
from hapfi_ros.streaming import StreamingPlanner
from hapfi_ros.training.frame_check import FrameCheckOptions, Frames, checked_model, fit, other_episode_frames, scores

from .test_model import TEXTS, random_frames, tiny_model, tiny_tokenizer
from .test_streaming import episode_frames

torch.set_num_threads(1)


@pytest.mark.parametrize("row", ["lang", "boxes", "rgb-history"])
def test_a_frame_check_needs_a_row_reading_rgb_and_boxes(row):
    with pytest.raises(InvalidInput, match="frame check needs a row reading RGB and boxes"):
        preset_config("small", row, freeze_rgb=True, frame_check_threshold=0.0)


def test_a_check_is_refused_for_a_row_without_rgb_before_anything_is_fitted():
    with pytest.raises(InvalidInput, match="frame check needs a row reading RGB and boxes"):
        checked_model(tiny_model("boxes"))


def test_a_frame_check_needs_a_frozen_rgb_encoder():
    with pytest.raises(InvalidInput, match="freeze_rgb False"):
        preset_config("small", "full", frame_check_threshold=0.0)
    assert preset_config("small", "current", freeze_rgb=True, frame_check_threshold=0.0).uses_frame_check


def test_the_paper_preset_has_a_frame_check_of_its_own_width():
    config = preset_config("paper", "full", freeze_rgb=True, frame_check_threshold=0.0)
    check = FrameCheck(config)
    assert check.blank.shape == (config.num_patches, config.vision_width)
    assert check.vit.config.hidden_size == config.frame_check_width
    with pytest.raises(InvalidInput, match="frame_check_width must be a positive multiple of 4"):
        preset_config("small", "full", freeze_rgb=True, frame_check_threshold=0.0, frame_check_width=30)


def with_threshold(model, threshold: float):
    model.config.frame_check_threshold = threshold
    return model


def test_frames_failing_the_check_are_read_as_the_black_frame():
    model = checked_model(tiny_model("full", freeze_rgb=True))
    rgb, boxes = random_frames(model.config, 6)
    with torch.no_grad():
        own, black, box_embedding = model.rgb(rgb), model.frame_check.blank, model.boxes(boxes)
        logits = model.frame_check.score(own, boxes)
        middle = float(logits.median())
        expected = {-math.inf: own + box_embedding, math.inf: black.expand_as(own) + box_embedding,
                    middle: torch.where((logits >= middle)[:, None, None], own, black) + box_embedding}
        for threshold, embedding in expected.items():
            assert torch.allclose(with_threshold(model, threshold).encode_frames(rgb, boxes), embedding)
    assert 0 < int((logits < middle).sum()) < len(logits)
    assert torch.allclose(black, model.rgb(torch.zeros(1, *rgb.shape[1:]))[0])


def test_the_planner_says_which_frames_its_check_withdrew():
    tokenizer = tiny_tokenizer()
    model = checked_model(tiny_model("full", tokenizer, freeze_rgb=True))
    [image], [detections] = episode_frames(1)
    for threshold, withdrawn in ((-math.inf, False), (math.inf, True)):
        planner = StreamingPlanner(with_threshold(model, threshold), tokenizer)
        planner.reset(TEXTS[0])
        assert planner.step(image, detections).frame_withdrawn is withdrawn
    unchecked = StreamingPlanner(tiny_model("full", tokenizer), tokenizer)
    unchecked.reset(TEXTS[0])
    assert unchecked.step(image, detections).frame_withdrawn is False


def test_the_check_learns_to_tell_own_frames_from_another_episodes():
    model = checked_model(tiny_model("full", freeze_rgb=True))
    config = model.config
    generator = torch.Generator().manual_seed(3)
    episodes = torch.arange(32).repeat_interleave(4)                                # 32 episodes of 4 frames
    boxes = torch.zeros(len(episodes), config.image_size, config.image_size, dtype=torch.uint8)
    for frame, episode in enumerate(episodes.tolist()):                              # a box per episode's class
        row, column = divmod(episode % 9, 3)
        boxes[frame, row * 9:row * 9 + 9, column * 9:column * 9 + 9] = 1 + episode % 20
    rgb = torch.rand((len(episodes), 3, config.image_size, config.image_size), generator=generator) * 0.2
    rgb[:, 0] += boxes.float() / 20.0                                                # the frame shows its box
    with torch.no_grad():
        frames = Frames(model.rgb(rgb).half(), boxes, episodes)
    losses = fit(model, frames, FrameCheckOptions("", "", "", epochs=12, batch_size=32, lr=1e-2, progress=False))
    own = scores(model, frames.rgb_embedding, frames.boxes)
    other = scores(model, frames.rgb_embedding[other_episode_frames(episodes, generator)], frames.boxes)
    assert losses[-1] < 0.5 * losses[0]
    assert float((own[:, None] > other[None, :]).float().mean()) > 0.9                 # ranking AUC


def test_another_episodes_frames_are_of_another_episode():
    episodes = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2])
    picks = other_episode_frames(episodes, torch.Generator().manual_seed(0))
    assert (episodes[picks] != episodes).all()


def test_a_new_check_starts_afresh_from_its_seed_whatever_check_the_model_had():
    model = checked_model(tiny_model("full", freeze_rgb=True), seed=1)
    with torch.no_grad():
        model.frame_check.out.bias.fill_(5.0)
    again, other = checked_model(model, seed=1), checked_model(model, seed=2)
    fresh = checked_model(tiny_model("full", freeze_rgb=True), seed=1)
    assert torch.equal(again.frame_check.out.weight, fresh.frame_check.out.weight)
    assert float(again.frame_check.out.bias.detach()) != 5.0
    assert not torch.equal(again.frame_check.out.weight, other.frame_check.out.weight)
    assert torch.equal(again.heads["action"].net[0].weight, model.heads["action"].net[0].weight)


def test_a_checked_checkpoint_loads_with_its_check_and_threshold(tmp_path):
    tokenizer = tiny_tokenizer()
    model = with_threshold(checked_model(tiny_model("full", tokenizer, freeze_rgb=True)), 0.25)
    save_checkpoint(tmp_path / "checked", model, tokenizer)
    loaded, _, _ = load_checkpoint(tmp_path / "checked")
    assert loaded.config == dataclasses.replace(model.config) and loaded.config.frame_check_threshold == 0.25
    assert loaded.frame_check.config is loaded.config
    rgb, boxes = random_frames(model.config, 4)
    with torch.no_grad():
        assert torch.equal(loaded.encode_frames(rgb, boxes), model.encode_frames(rgb, boxes))
