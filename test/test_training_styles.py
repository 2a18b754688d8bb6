"""hapfi train --scene-style plain|randomised|mixed and --camera: the training, hold-out and closed-loop renders
look as asked, their labels as plain, the same for a seed; recorded in the checkpoint; held-out cameras refused."""

from types import SimpleNamespace

import numpy as np
import pytest

from hapfi_ros.alfred.synth import Appearance
from hapfi_ros.cameras import resolve_camera
from hapfi_ros.cli import main
from hapfi_ros.errors import InvalidInput
from hapfi_ros.training.dagger import collect
from hapfi_ros.training.dataset import episode_scene_styles
from hapfi_ros.training.trainer import SequenceSource, holdout_sources, train

from .conftest import FIXTURE_ALFRED
from .test_dagger import StuckPlanner
from .test_heldout_cameras import options


def frames_and_labels(sequences) -> tuple[list, list]:
    return ([sequence.images for sequence in sequences],
            [(sequence.subgoals, sequence.recovery, sequence.detections) for sequence in sequences])


def differ(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return not all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_mixed_randomises_a_seeded_half_of_the_episodes() -> None:
    styles = episode_scene_styles("mixed", 40, seed=3)
    assert styles.count("randomised") == 20 and styles.count("plain") == 20
    assert styles == episode_scene_styles("mixed", 40, seed=3) != episode_scene_styles("mixed", 40, seed=4)
    assert episode_scene_styles("randomised", 3, 0) == ["randomised"] * 3
    assert episode_scene_styles("plain", 2, 0) == ["plain"] * 2
    with pytest.raises(InvalidInput, match="unknown scene style"):
        episode_scene_styles("sepia", 2, 0)


@pytest.mark.parametrize("style, camera", [("randomised", None), ("mixed", None), ("plain", "monochrome")])
def test_the_style_and_camera_reach_the_training_renders_and_leave_the_labels(fixture_episodes, style,
                                                                              camera) -> None:
    episodes = fixture_episodes[:4]
    spec = None if camera is None else resolve_camera(camera)
    plain = frames_and_labels(SequenceSource(episodes, True, 28, 0.5, cache_seed=3).sequences(range(4), seed=7))
    seen = SequenceSource(episodes, True, 28, 0.5, cache_seed=3, camera=spec, scene_style=style)
    images, labels = frames_and_labels(seen.sequences(range(4), seed=7))
    assert labels == plain[1]
    changed = [differ(a, b) for a, b in zip(images, plain[0], strict=True)]
    expected = [name == "randomised" or camera is not None for name in seen.scene_styles]
    assert changed == expected and any(changed)
    again = SequenceSource(episodes, True, 28, 0.5, cache_seed=3, camera=spec, scene_style=style)
    assert not any(differ(a, b) for a, b in zip(images, frames_and_labels(again.sequences(range(4), seed=7))[0],
                                                strict=True))


def test_the_holdout_is_rendered_in_the_runs_style_and_camera(fixture_episodes) -> None:
    episodes = fixture_episodes[:2]
    plain, _ = holdout_sources(episodes, True, 28, 0.5, None)
    styled, seen = holdout_sources(episodes, True, 28, 0.5, resolve_camera("jpeg"), scene_style="randomised",
                                   training_camera=resolve_camera("monochrome"))
    plain_images, plain_labels = frames_and_labels(plain.sequences([0, 1], 0))
    for source in (styled, seen):
        images, labels = frames_and_labels(source.sequences([0, 1], 0))
        assert labels == plain_labels and all(differ(a, b) for a, b in zip(images, plain_images, strict=True))
    grey = styled.sequences([0], 0)[0].images[0]
    assert np.array_equal(grey[..., 0], grey[..., 1])  # through the training camera (monochrome)


def test_the_closed_loop_collector_renders_each_episodes_appearance(fixture_episodes, scenes) -> None:
    episodes = fixture_episodes[:2]
    planner = StuckPlanner(SimpleNamespace(image_size=28))  # reads no frames: the same states whatever it sees
    plain = collect(planner, episodes, seed=2, scene_objects=scenes, workers=1)
    appearances = [Appearance(scene_style="randomised"), Appearance()]
    styled = collect(planner, episodes, seed=2, scene_objects=scenes, workers=1, appearances=appearances)
    for index, (a, b) in enumerate(zip(plain.sequences, styled.sequences, strict=True)):
        assert (a.subgoals, a.history, a.recovery, a.detections) == (b.subgoals, b.history, b.recovery, b.detections)
        assert differ(a.images, b.images) == (index == 0)
    again = collect(planner, episodes, seed=2, scene_objects=scenes, workers=1, appearances=appearances)
    assert not differ(styled.sequences[0].images, again.sequences[0].images)
    with pytest.raises(ValueError, match="appearances"):
        collect(planner, episodes, seed=2, scene_objects=scenes, appearances=appearances[:1])


def test_training_records_the_style_and_camera_and_refuses_held_out_ones(tmp_path, capsys) -> None:
    from hapfi_ros.model.checkpoint import load_checkpoint

    train(options(tmp_path / "mixed", scene_style="mixed", camera="low-light"))
    _, _, metadata = load_checkpoint(tmp_path / "mixed")
    assert (metadata["training"]["scene_style"], metadata["training"]["camera"]) == ("mixed", "low-light")
    for bad, message in (({"camera": "heldout-lens"}, "held-out family"), ({"scene_style": "sepia"}, "scene style")):
        with pytest.raises(InvalidInput, match=message):
            train(options(tmp_path / "bad", **bad))
        assert not (tmp_path / "bad").exists()  # refused before anything is loaded or written
    assert main(["train", "--alfred-dir", str(FIXTURE_ALFRED), "--out", str(tmp_path / "cli"), "--row", "full",
                 "--camera", "heldout-sensor"]) == 2
    assert "held-out family" in capsys.readouterr().err and not (tmp_path / "cli").exists()
