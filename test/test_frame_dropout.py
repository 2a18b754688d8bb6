"""Modality dropout (``--frame-dropout``): the share of dropped sequences, their three modes, labels and boxes
kept, the same frames whether E^O is cached or not, and the same draws for the same seed."""

import json
from collections import Counter

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from hapfi_ros.alfred.synth import render_episode
from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.errors import InvalidInput
from hapfi_ros.training.dataset import (
    FRAME_DROPOUT_MODES,
    FrameDropout,
    cache_frames,
    from_synthetic,
)
from hapfi_ros.training.trainer import BatchDataset, SequenceSource, TrainOptions, train

from .conftest import FIXTURE_ALFRED
from .test_model import tiny_model, tiny_tokenizer
from .test_training import VISUAL_TINY

SIZE = 28  # test_model's TINY image size


def rendered(count: int = 4, size: int = SIZE) -> list:
    episodes = load_episodes(FIXTURE_ALFRED, "train")[:count]
    return [from_synthetic(render_episode(episode, seed=index, size=size, failure_rate=0.5))
            for index, episode in enumerate(episodes)]


def test_the_share_is_honoured_in_equal_thirds_and_the_draw_follows_seed_and_epoch() -> None:
    dropout = FrameDropout(0.2, seed=5, image_size=SIZE)
    modes = dropout.modes(1000, epoch=0)
    assert len(modes) == 200 and all(0 <= index < 1000 for index in modes)
    assert Counter(modes.values()) == {"blank": 67, "swap": 67, "noise": 66}
    assert modes == FrameDropout(0.2, seed=5, image_size=SIZE).modes(1000, epoch=0)
    assert modes != dropout.modes(1000, epoch=1) and modes != FrameDropout(0.2, 6, SIZE).modes(1000, 0)
    assert FrameDropout(0.0, 5, SIZE).modes(1000, 0) == {} and len(FrameDropout(1.0, 5, SIZE).modes(7, 0)) == 7
    with pytest.raises(InvalidInput, match="between 0 and 1"):
        FrameDropout(1.5, 0, SIZE)


@pytest.mark.parametrize("mode", FRAME_DROPOUT_MODES)
def test_each_mode_replaces_the_frames_only(mode) -> None:
    sequences = rendered()
    before = [[image.copy() for image in sequence.images] for sequence in sequences]
    dropout = FrameDropout(0.5, seed=1, image_size=SIZE)
    dropped = dropout.drop(sequences[0], mode, 0, len(sequences), 0, lambda index: sequences[index])
    own = sequences[0]
    assert (dropped.subgoals, dropped.recovery, dropped.detections, dropped.instruction, dropped.history) == (
        own.subgoals, own.recovery, own.detections, own.instruction, own.history)
    assert len(dropped.images) == len(own.images)
    assert all(np.array_equal(image, kept) for image, kept in zip(own.images, before[0], strict=True))  # untouched
    assert not any(np.array_equal(image, kept) for image, kept in zip(dropped.images, before[0], strict=True))
    if mode == "blank":
        assert all(not image.any() for image in dropped.images)
    elif mode == "noise":
        assert all(any(np.array_equal(image, noise) for noise in dropout.noise) for image in dropped.images)
        assert len({image.tobytes() for image in dropped.images}) > 1
    else:  # another sequence's frames, step by step (its last one past its end)
        donors = [sequence for sequence in sequences[1:]
                  if np.array_equal(sequence.images[0], dropped.images[0])]
        assert len(donors) == 1
        donor = donors[0]
        for step, image in enumerate(dropped.images):
            assert np.array_equal(image, donor.images[min(step, len(donor.images) - 1)])
    again = dropout.drop(sequences[0], mode, 0, len(sequences), 0, lambda index: sequences[index])
    assert all(np.array_equal(a, b) for a, b in zip(dropped.images, again.images, strict=True))


@pytest.mark.parametrize("mode", FRAME_DROPOUT_MODES)
def test_on_cached_features_dropout_gives_the_encoding_of_the_same_frames(mode) -> None:
    model = tiny_model("full", tiny_tokenizer(), freeze_rgb=True)
    fresh = rendered()
    cached = [cache_frames(sequence, model) for sequence in rendered()]
    masks = [sequence.box_masks.clone() for sequence in cached]
    dropout = FrameDropout(0.5, seed=2, image_size=SIZE)
    dropout.encode_with(model)
    from_images = cache_frames(dropout.drop(fresh[1], mode, 1, 4, 3, lambda index: fresh[index]), model)
    from_cache = dropout.drop(cached[1], mode, 1, 4, 3, lambda index: cached[index])
    torch.testing.assert_close(from_cache.rgb_embedding.float(), from_images.rgb_embedding.float(),
                               atol=2e-3, rtol=1e-3)
    assert torch.equal(from_cache.box_masks, masks[1]) and from_cache.subgoals == cached[1].subgoals
    assert not torch.equal(from_cache.rgb_embedding, cached[1].rgb_embedding)


def test_an_epochs_batches_drop_the_drawn_sequences_and_keep_every_label() -> None:
    tokenizer = tiny_tokenizer()
    model = tiny_model("full", tokenizer, freeze_rgb=True)
    episodes = load_episodes(FIXTURE_ALFRED, "train")
    source = SequenceSource(episodes, True, SIZE, 0.5, cache_model=model, cache_seed=1)
    dropout = FrameDropout(0.5, seed=3, image_size=SIZE)
    dropout.encode_with(model)
    batches = [[index] for index in range(len(source))]
    plain = BatchDataset(source, batches, 0, model.config, tokenizer, 0, 1)
    dropping = BatchDataset(source, batches, 0, model.config, tokenizer, 0, 1, dropout, epoch=2)
    assert len(dropping.dropped) == round(0.5 * len(source))
    for index in range(len(source)):
        (kept, steps), (seen, seen_steps) = plain[index], dropping[index]
        assert steps == seen_steps and torch.equal(kept.targets, seen.targets)
        assert torch.equal(kept.recovery, seen.recovery) and torch.equal(kept.boxes, seen.boxes)
        assert torch.equal(kept.subgoal_ids, seen.subgoal_ids)
        assert torch.equal(kept.rgb_embedding, seen.rgb_embedding) == (index not in dropping.dropped)


def test_training_with_frame_dropout_is_deterministic_and_refused_where_no_rgb_is_read(tmp_path) -> None:
    tiny = json.dumps({**json.loads(VISUAL_TINY), "freeze_rgb": True})

    def run(out, share: float) -> dict[str, torch.Tensor]:
        train(TrainOptions(alfred_dir=str(FIXTURE_ALFRED), out=str(out), row="full", epochs=1, batch_steps=24,
                           holdout_fraction=0.3, overrides=tiny, progress=False, seed=3, frame_dropout=share,
                           selection_camera="none"))
        return load_file(str(out / "model.safetensors"))

    first, second, without = run(tmp_path / "a", 0.5), run(tmp_path / "b", 0.5), run(tmp_path / "c", 0.0)
    assert all(torch.equal(first[name], second[name]) for name in first)
    assert not all(torch.equal(first[name], without[name]) for name in first)
    metadata = json.loads((tmp_path / "a" / "config.json").read_text())["metadata"]["training"]
    assert metadata["frame_dropout"] == 0.5
    with pytest.raises(InvalidInput, match="does not read"):
        train(TrainOptions(alfred_dir=str(FIXTURE_ALFRED), out=str(tmp_path / "d"), row="boxes", frame_dropout=0.2))
