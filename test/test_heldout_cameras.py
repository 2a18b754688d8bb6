"""The held-out camera family: for reports only, refused by every training and selection code path; and the
selection that also scores the hold-out through the randomised camera."""

import json

import numpy as np
import pytest

from hapfi_ros.alfred.synth import camera_rng
from hapfi_ros.cameras import CAMERAS, HELDOUT_CAMERAS, HeldoutCamera, is_heldout, refuse_heldout, resolve_camera
from hapfi_ros.cli import main
from hapfi_ros.errors import InvalidInput
from hapfi_ros.training.trainer import SequenceSource, TrainOptions, combined_selection, train

from .conftest import FIXTURE_ALFRED
from .test_training import VISUAL_TINY

#: A held-out camera reached through ``module:function`` (an instance is a callable (image, rng) -> image).
FIXED_LENS = HeldoutCamera(distortion=0.1, vignetting=0.4)


def options(out, **changes) -> TrainOptions:
    base = dict(alfred_dir=str(FIXTURE_ALFRED), out=str(out), row="full", epochs=1, batch_steps=24,
                holdout_fraction=0.3, overrides=VISUAL_TINY, progress=False, seed=3)
    return TrainOptions(**{**base, **changes})


def test_the_family_is_built_in_for_reports_and_unlike_the_frames() -> None:
    assert HELDOUT_CAMERAS == ("heldout-lens", "heldout-sensor") and set(HELDOUT_CAMERAS) <= set(CAMERAS)
    image = np.random.default_rng(0).integers(0, 256, (40, 48, 3), dtype=np.uint8)
    for name in HELDOUT_CAMERAS:
        camera = resolve_camera(name)
        seen = camera.for_episode(camera_rng(3, "trial_T1:0"))(image)
        assert is_heldout(camera) and seen.shape == image.shape and not np.array_equal(seen, image)
    grey = np.full((40, 48, 3), 128, np.uint8)  # the lens darkens the corners, not the centre
    lens = HeldoutCamera(vignetting=0.5)(grey, np.random.default_rng(0))
    assert lens[20, 24].tolist() == [128] * 3 and lens[0, 0].max() < 80
    assert not any(is_heldout(resolve_camera(name)) for name in CAMERAS if name not in HELDOUT_CAMERAS)
    assert is_heldout(resolve_camera("test.test_heldout_cameras:FIXED_LENS"))


@pytest.mark.parametrize("name", [*HELDOUT_CAMERAS, "test.test_heldout_cameras:FIXED_LENS"])
def test_training_and_selection_refuse_the_held_out_family(name, tmp_path, capsys) -> None:
    with pytest.raises(InvalidInput, match="held-out family"):
        refuse_heldout(resolve_camera(name), "this")
    with pytest.raises(InvalidInput, match="--selection-camera cannot use it"):
        train(options(tmp_path / "run", selection_camera=name))
    assert not (tmp_path / "run").exists()  # refused before anything is loaded or written
    with pytest.raises(InvalidInput, match="training and selection cannot use it"):
        SequenceSource([], True, 28, 0.5, camera=resolve_camera(name))
    assert main(["train", "--alfred-dir", str(FIXTURE_ALFRED), "--out", str(tmp_path / "cli"), "--row", "full",
                 "--selection-camera", name]) == 2
    assert "held-out family" in capsys.readouterr().err


def test_selection_of_a_row_reading_rgb_is_the_mean_over_plain_and_randomised_frames(tmp_path) -> None:
    assert combined_selection(120.0, 80.0) == 100.0
    train(options(tmp_path / "full", failure_rate=1.0))
    [record] = [json.loads(line) for line in (tmp_path / "full" / "train_log.jsonl").read_text().splitlines()]
    holdout = record["holdout"]
    camera = holdout["camera"]
    assert camera["name"] == "randomised" and camera["recovery_steps"] == holdout["recovery_steps"] > 0
    assert holdout["selection"] == pytest.approx(0.5 * (holdout["plain_selection"] + camera["selection"]))
    assert holdout["plain_selection"] == pytest.approx(holdout["total"] + 0.5 * holdout["recovery_total"])
    train(options(tmp_path / "plain", selection_camera="none"))
    [plain] = [json.loads(line) for line in (tmp_path / "plain" / "train_log.jsonl").read_text().splitlines()]
    assert "camera" not in plain["holdout"] and plain["holdout"]["total"] == holdout["total"]


def test_the_selection_cameras_hold_out_has_other_frames_and_the_same_worlds(fixture_episodes) -> None:
    plain = SequenceSource(fixture_episodes[:2], True, 28, 0.5).sequences([0, 1], seed=7)
    seen = SequenceSource(fixture_episodes[:2], True, 28, 0.5, camera=resolve_camera("randomised")).sequences(
        [0, 1], seed=7)
    for a, b in zip(plain, seen, strict=True):
        assert (a.subgoals, a.recovery, a.detections) == (b.subgoals, b.recovery, b.detections)
        assert not all(np.array_equal(x, y) for x, y in zip(a.images, b.images, strict=True))


def test_rows_that_read_no_pixels_are_selected_on_plain_frames(tmp_path) -> None:
    train(options(tmp_path / "boxes", row="boxes"))
    [record] = [json.loads(line) for line in (tmp_path / "boxes" / "train_log.jsonl").read_text().splitlines()]
    assert "camera" not in record["holdout"] and "plain_selection" not in record["holdout"]
