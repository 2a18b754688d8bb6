"""``--camera``: the built-in cameras, a ``module:function`` camera, and the frames every producer hands on."""

import json
from pathlib import Path

import numpy as np
import pytest

from hapfi_ros.alfred.bags import find_episode_bags, read_episode_bag
from hapfi_ros.alfred.executor import EpisodeRun
from hapfi_ros.alfred.synth import Appearance, camera_rng, render_episode, through_camera
from hapfi_ros.cameras import CAMERAS, resolve_camera
from hapfi_ros.cli import main
from hapfi_ros.errors import InvalidInput

REPO = Path(__file__).resolve().parents[1]


def invert(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A camera for the ``module:function`` tests: the negative, plus one random level per frame."""
    return (255 - image) // 2 + np.uint8(rng.integers(0, 100))


def grey_plane(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A camera that breaks the contract: a single plane."""
    return image[..., 0]


def frame(seed: int = 0, size: int = 64) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (size, size + 8, 3), dtype=np.uint8)


@pytest.mark.parametrize("name", list(CAMERAS))
def test_each_built_in_keeps_shape_and_dtype_and_is_deterministic_per_seed(name):
    images = [frame(1), frame(2)]

    def seen(seed, episode="trial_T1:0"):
        camera = resolve_camera(name).for_episode(camera_rng(seed, episode))
        return [camera(image.copy()) for image in images]

    first = seen(3)
    assert all(out.shape == image.shape and out.dtype == np.uint8 for out, image in zip(first, images, strict=True))
    assert all(np.array_equal(a, b) for a, b in zip(first, seen(3), strict=True))
    if name != "identity":
        assert any(not np.array_equal(out, image) for out, image in zip(first, images, strict=True))


def test_identity_is_a_no_op_and_randomised_differs_by_seed_and_episode():
    image = frame()
    assert resolve_camera("identity").for_episode(camera_rng(0, "e"))(image) is image
    randomised = resolve_camera("randomised")
    outs = [randomised.for_episode(camera_rng(seed, episode))(image) for seed, episode in
            [(0, "a"), (1, "a"), (0, "b")]]
    assert not np.array_equal(outs[0], outs[1]) and not np.array_equal(outs[0], outs[2])


def test_monochrome_and_low_light_do_what_they_say():
    image = frame()
    grey = resolve_camera("monochrome").for_episode(camera_rng(0, "e"))(image)
    assert np.array_equal(grey[..., 0], grey[..., 1]) and np.array_equal(grey[..., 1], grey[..., 2])
    dark = resolve_camera("low-light").for_episode(camera_rng(0, "e"))(image)
    assert dark.mean() < 0.5 * image.mean()


def test_a_module_function_camera_works_and_a_broken_one_is_refused_clearly():
    camera = resolve_camera("test.test_cameras:invert")
    assert camera.name == "test.test_cameras:invert"
    image = frame()
    out = camera.for_episode(camera_rng(4, "e"))(image)
    rng = camera_rng(4, "e")
    assert np.array_equal(out, invert(image, rng))
    with pytest.raises(InvalidInput, match=r"must return a uint8 array of the frame's shape .* shape \(32, 24\)"):
        resolve_camera("test.test_cameras:grey_plane")


@pytest.mark.parametrize("spec", ["fisheye", "test.test_cameras:nothing", "no_such_module_here:f", "json:decoder",
                                  "test.test_cameras:"])
def test_a_bad_spec_says_what_is_built_in(spec):
    with pytest.raises(InvalidInput) as error:
        resolve_camera(spec)
    assert repr(spec) in str(error.value) or "not a callable" in str(error.value)
    if "not a callable" not in str(error.value):
        assert all(name in str(error.value) for name in CAMERAS)


def test_the_command_line_refuses_a_bad_camera_and_lists_the_built_ins(capsys):
    with pytest.raises(SystemExit) as exit_code:
        main(["synth", "--alfred-dir", "x", "--out", "y", "--camera", "fisheye"])
    assert exit_code.value.code == 2
    error = capsys.readouterr().err
    assert "--camera" in error and all(name in error for name in CAMERAS)
    for command in (["synth"], ["rollout"], ["evaluate"]):
        with pytest.raises(SystemExit):
            main([*command, "--help"])
        out = capsys.readouterr().out
        assert all(name in "".join(out.split()) for name in CAMERAS)  # wrapped at hyphens
    from hapfi_ros.nodes.alfred_sim import main as alfred_sim

    with pytest.raises(SystemExit) as exit_code:
        alfred_sim(["alfred_sim", "--episode", "bags", "--camera", "fisheye"])
    error = capsys.readouterr().err
    assert exit_code.value.code == 2 and all(name in error for name in CAMERAS)


def test_hapfi_synth_writes_randomised_scenes_through_a_camera(tmp_path, capsys):
    from test.conftest import FIXTURE_ALFRED, ROOM

    scenes = tmp_path / "scene_objects.json"
    scenes.write_text(json.dumps({f"FloorPlan{n}": ROOM for n in range(1, 500)}))
    assert main(["synth", "--alfred-dir", str(FIXTURE_ALFRED), "--split", "train", "--out", str(tmp_path / "bags"),
                 "--limit", "1", "--size", "48", "--scene-objects", str(scenes), "--scene-style", "randomised",
                 "--camera", "monochrome"]) == 0
    [bag] = find_episode_bags(tmp_path / "bags")
    episode = read_episode_bag(bag)
    assert (episode.metadata["scene_style"], episode.metadata["camera"]) == ("randomised", "monochrome")
    assert all(np.array_equal(step.image[..., 0], step.image[..., 2]) for step in episode.steps)
    with pytest.raises(SystemExit):
        main(["synth", "--alfred-dir", "x", "--out", "y", "--scene-style", "cartoon"])
    assert "plain" in capsys.readouterr().err


def test_synth_camera_changes_the_frames_only_and_bags_see_it_the_same(fixture_episodes, scenes):
    episode = fixture_episodes[0]
    plain = render_episode(episode, 2, 48, 1.0, scenes)
    camera = resolve_camera("randomised")
    seen = render_episode(episode, 2, 48, 1.0, scenes, Appearance(camera))
    assert seen.metadata == {**plain.metadata, "camera": "randomised"} and plain.metadata["camera"] == "identity"
    for a, b in zip(plain.steps, seen.steps, strict=True):
        assert a.detections == b.detections and a.expert == b.expert and a.recovery == b.recovery
        assert np.array_equal(a.labels["patch_classes"], b.labels["patch_classes"])
        assert not np.array_equal(a.image, b.image)
    # A bag seen through the camera afterwards (``evaluate --bags --camera``) is the episode rendered through it.
    later = through_camera(render_episode(episode, 2, 48, 1.0, scenes), camera)
    assert all(np.array_equal(a.image, b.image) for a, b in zip(later.steps, seen.steps, strict=True))


def test_closed_loop_frames_go_through_the_camera(fixture_episodes, scenes):
    episode = fixture_episodes[1]
    plain = EpisodeRun(episode, 5, 0.5, scenes, 48)
    grey = EpisodeRun(episode, 5, 0.5, scenes, 48, appearance=Appearance(resolve_camera("monochrome")))
    assert grey.metadata()["camera"] == "monochrome"
    for subgoal in episode.subgoals[:3]:
        a, b = plain.observation(), grey.observation()
        assert a.detections == b.detections and not np.array_equal(a.image, b.image)
        assert np.array_equal(b.image[..., 0], b.image[..., 2])
        assert plain.execute(subgoal) == grey.execute(subgoal)


def test_evaluate_bags_sees_the_frames_through_the_camera(monkeypatch, capsys):
    """End to end: ``hapfi evaluate --bags bags --camera monochrome --limit 1``, the planner's inputs caught."""
    import hapfi_ros.training.dataset as dataset

    bags = REPO / "bags"
    checkpoint = REPO / "models" / "hapfi-full"
    if not find_episode_bags(bags) or not (checkpoint / "config.json").is_file():
        pytest.skip("the bundled bags and models/hapfi-full are needed")
    given = []
    real = dataset.from_synthetic
    monkeypatch.setattr(dataset, "from_synthetic", lambda episode: given.append(episode) or real(episode))
    assert main(["evaluate", "--checkpoint", str(checkpoint), "--bags", str(bags), "--camera", "monochrome",
                 "--limit", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["camera"] == "monochrome" and result["episodes"] == 1
    original = read_episode_bag(find_episode_bags(bags)[0])
    [seen] = given
    assert len(seen.steps) == len(original.steps)
    for a, b in zip(original.steps, seen.steps, strict=True):
        assert a.detections == b.detections
        assert not np.array_equal(a.image, b.image) and np.array_equal(b.image[..., 0], b.image[..., 1])


def test_cameras_load_without_torch_or_the_renderer():
    import subprocess
    import sys

    code = ("import sys, hapfi_ros.cameras; "
            "print(sorted(m for m in ('torch', 'cv2', 'hapfi_ros.alfred.render') if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert loaded.stdout.strip() == "[]"
