"""``hapfi convert``: episode bags from real raw frames, on the project's tiny raw-image fixture."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from hapfi_ros import cli
from hapfi_ros.alfred.bags import find_episode_bags, read_episode_bag
from hapfi_ros.alfred.convert import convert_episodes, load_detections
from hapfi_ros.errors import InvalidInput

FIXTURE = Path(__file__).parent / "fixtures" / "raw_images"
JSON = FIXTURE / "json_2.1.0"
TRIAL = "trial_T0000_000008"
FRAMES = FIXTURE / "valid_seen" / "pick_and_place_simple-Book-None-Sofa-201" / TRIAL / "raw_images"


def test_frames_are_the_first_image_of_each_subgoal():
    episodes = convert_episodes(JSON, FIXTURE, "valid_seen")
    assert len(episodes) == 2
    episode = episodes[0]
    assert episode.metadata["source"] == "real" and episode.metadata["episode"] == f"{TRIAL}:0"
    assert [s.expert.words() for s in episode.steps] == [
        "Navigate DiningTable", "PickupObject Book", "Navigate Sofa", "PutObject Book Sofa", "Stop"]
    for step, index in zip(episode.steps, (0, 6, 8, 14, 15), strict=True):
        path = next(FRAMES.glob(f"{index:09d}.*"))
        expected = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        assert np.array_equal(step.image, expected)
        assert step.detections["detections"] == [] and (step.detections["width"], step.detections["height"]) == (32, 24)
    assert len(convert_episodes(JSON, FIXTURE, "valid_seen", limit=1)) == 1


def test_detections_file_and_its_errors(tmp_path):
    good = tmp_path / "detections.json"
    good.write_text(json.dumps({TRIAL: {"000000006.png": [{"label": "Book", "score": 0.8, "bbox": [1, 2, 10, 12]}]}}))
    episode = convert_episodes(JSON, FIXTURE, "valid_seen", load_detections(good))[0]
    assert episode.steps[1].detections["detections"] == [{"label": "Book", "score": 0.8, "bbox": [1, 2, 10, 12]}]
    assert episode.steps[0].detections["detections"] == []
    for content, message in (({TRIAL: {"0.png": [{"label": "Dragon", "bbox": [0, 0, 1, 1]}]}}, "unknown label"),
                             ({TRIAL: {"0.png": [{"label": "Book", "bbox": [5, 0, 1, 1]}]}}, "bbox"),
                             ([], "expected")):
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(content))
        with pytest.raises(InvalidInput, match=message):
            load_detections(bad)


def test_missing_frame_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="raw frame 000000000"):
        convert_episodes(JSON, tmp_path, "valid_seen")


def test_hapfi_convert_writes_bags(tmp_path, capsys):
    out = tmp_path / "bags"
    assert cli.main(["convert", "--alfred-dir", str(JSON), "--images-dir", str(FIXTURE), "--split", "valid_seen",
                     "--out", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["bags"] == 2
    bags = find_episode_bags(out)
    assert [b.name for b in bags] == [f"{TRIAL}_0", f"{TRIAL}_1"]
    read = read_episode_bag(bags[1])
    assert read.metadata["annotation"] == 1 and len(read.steps) == 5
    assert cli.main(["convert", "--alfred-dir", str(JSON), "--images-dir", str(tmp_path / "none"),
                     "--out", str(tmp_path / "x")]) == 2
    assert "images folder not found" in capsys.readouterr().err
