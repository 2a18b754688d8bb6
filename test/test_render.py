"""Rendered synthetic episodes: determinism, honest frames, detections, injected failures."""

import hashlib
import json

import cv2
import numpy as np
import pytest

from hapfi_ros.alfred.render import (
    PLAIN_STYLE,
    RANDOMISED_STYLE_VERSION,
    RENDER_VERSION,
    Drawn,
    RandomisedStyle,
    class_look,
    detect,
    place_view,
    render_view,
    scene_style,
)
from hapfi_ros.alfred.synth import (
    REPORT_LEAD_NS,
    Appearance,
    executed_reports,
    render_episode,
    step_stamp,
)
from hapfi_ros.alfred.world import WorldState
from hapfi_ros.errors import InvalidInput
from hapfi_ros.vocab import OBJECT_INDEX, TASK_TYPES


def labels(drawn):
    return [thing.label for thing in drawn]


def test_deterministic_for_a_seed_and_different_across_seeds(valid_seen_episodes, alfred_scenes):
    episode = valid_seen_episodes[100]
    first = render_episode(episode, 3, 64, 0.5, alfred_scenes)
    again = render_episode(episode, 3, 64, 0.5, alfred_scenes)
    other = render_episode(episode, 4, 64, 0.5, alfred_scenes)
    assert first.metadata == again.metadata
    assert all(np.array_equal(a.image, b.image) and a.detections == b.detections
               for a, b in zip(first.steps, again.steps, strict=True))
    assert not all(np.array_equal(a.image, b.image) for a, b in zip(first.steps, other.steps, strict=False))


def test_steps_images_and_detections_follow_the_contract(valid_seen_episodes, alfred_scenes):
    for task_type in TASK_TYPES:
        episode = next(e for e in valid_seen_episodes if e.task_type == task_type)
        rendered = render_episode(episode, 0, 96, 0.0, alfred_scenes)
        assert [s.expert for s in rendered.steps] == episode.subgoals
        assert rendered.steps[-1].expert.action == "Stop"
        assert rendered.metadata["source"] == "synthetic" and rendered.metadata["episode"] == episode.episode_id
        for step in rendered.steps:
            assert step.image.shape == (96, 96, 3) and step.image.dtype == np.uint8
            assert step.stamp_ns == step_stamp(step.step)
            message = json.loads(json.dumps(step.detections))
            assert message["stamp"] == {"sec": step.stamp_ns // 10**9, "nanosec": step.stamp_ns % 10**9}
            assert (message["width"], message["height"], message["frame_id"]) == (96, 96, "camera")
            for detection in message["detections"]:
                x0, y0, x1, y1 = detection["bbox"]
                assert 0 <= x0 < x1 <= 96 and 0 <= y0 < y1 <= 96
                assert detection["label"] in OBJECT_INDEX and 0 < detection["score"] < 1


def test_failures_at_the_rate_and_labelled_recovery(valid_seen_episodes, alfred_scenes):
    sample = valid_seen_episodes[::8]
    none = [render_episode(e, 0, 32, 0.0, alfred_scenes) for e in sample]
    assert not any(r.metadata["failures"] or any(s.recovery for s in r.steps) for r in none)
    always = [render_episode(e, 0, 32, 1.0, alfred_scenes) for e in sample]
    assert all(1 <= len(r.metadata["failures"]) <= 2 for r in always)
    half = [render_episode(e, 1, 32, 0.5, alfred_scenes) for e in sample]
    rate = sum(bool(r.metadata["failures"]) for r in half) / len(half)
    assert 0.35 < rate < 0.65
    kinds = set()
    for rendered, episode in zip(always, sample, strict=True):
        failures = rendered.metadata["failures"]
        assert len(rendered.steps) == len(episode.steps) + len(failures)
        for failure in failures:
            failed, recovery = rendered.steps[failure["step"]], rendered.steps[failure["step"] + 1]
            kinds.add(failure["kind"])
            assert recovery.recovery and recovery.expert == failed.expert
            if failure["kind"] == "wrong_navigation":
                assert failed.expert.action == "Navigate" and failure["shown"] != failure["intended"]
            else:
                assert failed.expert.action == "PickupObject"
        reports = executed_reports(rendered)
        assert len(reports) == len(rendered.steps) - 1
        for (stamp, report), step in zip(reports, rendered.steps[1:], strict=True):
            assert stamp == step.stamp_ns - REPORT_LEAD_NS and report["step"] == step.step - 1
            assert report["success"] is (not step.recovery)
    assert kinds == {"wrong_navigation", "drop"}


def test_frame_shows_what_is_in_view_only():
    view = place_view(1, "Fridge", ["CounterTop", "Fridge"])
    closed = WorldState("Fridge", "Fridge", contents={"Fridge": ["Apple"], "CounterTop": []})
    _, drawn = render_view(closed, view, 128, np.random.default_rng(0))
    assert "Apple" not in labels(drawn) and "Fridge" in labels(drawn)
    opened = closed.copy()
    opened.opened.add("Fridge")
    _, drawn = render_view(opened, view, 128, np.random.default_rng(0))
    assert "Apple" in labels(drawn)
    holding = closed.copy()
    holding.held = "Mug"
    _, drawn = render_view(holding, view, 128, np.random.default_rng(0))
    assert [t.role for t in drawn if t.label == "Mug"] == ["held"]


def test_switched_on_and_open_states_change_the_pixels():
    view = place_view(2, "Microwave", ["Microwave"])
    off = WorldState("Microwave", "Microwave", contents={"Microwave": []})
    on = off.copy()
    on.toggled_on.add("Microwave")
    opened = off.copy()
    opened.opened.add("Microwave")
    images = [render_view(s, view, 96, np.random.default_rng(5))[0] for s in (off, on, opened)]
    assert np.abs(images[0].astype(int) - images[1]).mean() > 1
    assert np.abs(images[0].astype(int) - images[2]).mean() > 1


def test_a_class_looks_the_same_everywhere():
    assert class_look("Apple") == class_look("Apple")
    assert class_look("AppleSliced").color == class_look("Apple").color
    assert len({class_look(name) for name in ("Apple", "Mug", "Knife", "Fridge", "Bowl")}) == 5


def test_detector_misses_small_boxes_more_than_large_ones():
    rng = np.random.default_rng(0)
    small = [Drawn("Apple", (10, 10, 14, 14), "background")] * 400
    large = [Drawn("Apple", (10, 10, 60, 60), "content")] * 400
    found_small = [d for d in detect(small, 100, rng, []) if d["label"] == "Apple"]
    found_large = [d for d in detect(large, 100, rng, []) if d["label"] == "Apple"]
    assert len(found_small) < 0.2 * 400 < 0.9 * 400 < len(found_large)
    assert any(d["bbox"] != [10, 10, 60, 60] for d in found_large)
    false_positives = detect([], 100, np.random.default_rng(1), ["Mug"] * 3) + detect(
        [], 100, np.random.default_rng(2), ["Mug"]) + detect([], 100, np.random.default_rng(3), ["Mug"])
    assert all(d["score"] < 0.7 for d in false_positives)


def test_confusable_partners_lie_in_the_room_and_never_the_episode_classes(valid_seen_episodes, alfred_scenes):
    from hapfi_ros.alfred.world import CONFUSABLE, confusable_partners, initial_world

    assert confusable_partners({"Knife", "Apple"}) == ["AppleSliced", "ButterKnife"]
    assert confusable_partners({"Knife", "ButterKnife"}) == []
    with_partners = placed = 0
    for number, episode in enumerate(valid_seen_episodes[:300]):
        used = {name for step in episode.steps for name in (step.subgoal.object, step.subgoal.receptacle)}
        partners = [name for name in confusable_partners(used) if name in CONFUSABLE or name.endswith("Sliced")]
        if not partners:
            continue
        with_partners += 1
        state, _ = initial_world(episode, alfred_scenes.get(episode.floor_plan, []), np.random.default_rng(number))
        lying = {name for objects in state.contents.values() for name in objects}
        placed += any(name in lying for name in partners)
    assert with_partners > 30
    assert 0.45 < placed / with_partners < 0.75  # CONFUSABLE_P = 0.6


def test_frame_labels_say_what_is_in_front_and_in_hand(valid_seen_episodes, alfred_scenes):
    from hapfi_ros.alfred.render import LABEL_GRID

    rendered = render_episode(valid_seen_episodes[7], 0, 112, 0.0, alfred_scenes)
    assert rendered.metadata["render_version"] == RENDER_VERSION
    held_somewhere = False
    for step in rendered.steps:
        labels = step.labels
        assert labels["patch_classes"].shape == (LABEL_GRID, LABEL_GRID)
        assert labels["place"] in labels["in_view"] and labels["place"] in set(labels["patch_classes"].ravel())
        if labels["held"]:
            held_somewhere = True
            assert labels["held"] in labels["in_view"]
    assert held_somewhere
    assert len({step.labels["place"] for step in rendered.steps}) > 1  # the agent moves, the label follows


def frames_digest(rendered) -> str:
    digest = hashlib.sha256()
    for step in rendered.steps:
        digest.update(step.image.tobytes())
        digest.update(json.dumps(step.detections, sort_keys=True).encode())
    return digest.hexdigest()[:16]


def test_plain_frames_of_the_plan_world_stay_bit_for_bit_those_of_renderer_version_2(fixture_episodes, scenes):
    """The shipped checkpoints and bags were made by these frames: the plain style in the plan world (the
    fixture episodes carry no scene) must not move a bit (digests taken before the randomised style and
    version 3's scene world were added)."""
    assert RENDER_VERSION == 3
    digests = [frames_digest(render_episode(episode, 5, 96, 1.0, scenes)) for episode in fixture_episodes[:3]]
    assert digests == ["f1306c87ca7d8c51", "7f162f2e81952d99", "a14a7e7f10005dec"]
    explicit = render_episode(fixture_episodes[0], 5, 96, 1.0, scenes, Appearance(scene_style="plain"))
    assert frames_digest(explicit) == digests[0]


def test_plain_frames_of_real_episodes_stay_bit_for_bit(valid_seen_episodes, alfred_scenes):
    cases = [(100, 3, 64, 0.5, "1905fc0411965fbd"), (7, 0, 112, 0.0, "041dcdae804e37cd"),
             (250, 11, 300, 0.5, "b0dcd33ba2cb4d8d")]
    for index, seed, size, failure_rate, digest in cases:
        assert frames_digest(render_episode(valid_seen_episodes[index], seed, size, failure_rate, alfred_scenes,
                                            world="plan")) == digest  # the world the shipped bags were drawn in


def apple_colour(style, seed: int = 0) -> np.ndarray:
    """The mean colour of the Apple's box in a frame of a counter with an apple, drawn in ``style``."""
    view = place_view(7, "CounterTop", ["CounterTop", "Fridge"])
    state = WorldState("CounterTop", "CounterTop", contents={"CounterTop": ["Apple"], "Fridge": []})
    image, drawn = render_view(state, view, 128, np.random.default_rng(seed), style)
    x0, y0, x1, y1 = next(thing.box for thing in drawn if thing.label == "Apple")
    return image[y0:y1, x0:x1].reshape(-1, 3).mean(axis=0)


def test_randomised_style_recolours_a_class_per_episode_and_repeats_for_the_same_one():
    plain = [apple_colour(PLAIN_STYLE), apple_colour(scene_style("plain", 2))]
    assert np.array_equal(plain[0], plain[1])
    first, again, other = (apple_colour(RandomisedStyle(key)) for key in (1, 1, 2))
    assert np.array_equal(first, again)
    assert np.abs(first - other).sum() > 30 and np.abs(first - plain[0]).sum() > 30
    # Over episodes the Apple's hue goes all round the circle: no fixed colour tells the class.
    hues = [cv2.cvtColor(np.uint8([[RandomisedStyle(key).look("Apple").color]]), cv2.COLOR_RGB2HSV)[0, 0, 0]
            for key in range(40)]
    assert np.histogram(hues, bins=6, range=(0, 180))[0].min() >= 2
    assert RandomisedStyle(3).look("AppleSliced").color == RandomisedStyle(3).look("Apple").color
    assert RandomisedStyle(3).look("Apple").shape == class_look("Apple").shape


def test_randomised_episodes_are_deterministic_and_change_only_the_pixels(fixture_episodes, scenes):
    episode = fixture_episodes[2]
    randomised = Appearance(scene_style="randomised")
    plain = render_episode(episode, 4, 64, 1.0, scenes)
    first = render_episode(episode, 4, 64, 1.0, scenes, randomised)
    again = render_episode(episode, 4, 64, 1.0, scenes, randomised)
    other_seed = render_episode(episode, 5, 64, 1.0, scenes, randomised)
    assert frames_digest(first) == frames_digest(again) != frames_digest(other_seed)
    assert first.metadata == {**plain.metadata, "scene_style": "randomised", "style_version": RANDOMISED_STYLE_VERSION}
    assert plain.metadata["scene_style"] == "plain" and "style_version" not in plain.metadata
    for a, b in zip(plain.steps, first.steps, strict=True):
        assert a.detections == b.detections and a.expert == b.expert and a.recovery == b.recovery
        assert {k: v for k, v in a.labels.items() if k != "patch_classes"} == \
            {k: v for k, v in b.labels.items() if k != "patch_classes"}
        assert np.array_equal(a.labels["patch_classes"], b.labels["patch_classes"])
        assert b.image.shape == a.image.shape and b.image.dtype == np.uint8
        assert np.abs(a.image.astype(int) - b.image).mean() > 10
    with pytest.raises(InvalidInput, match="plain, randomised"):
        Appearance(scene_style="cartoon")
