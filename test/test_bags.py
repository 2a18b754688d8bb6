"""Episode bags: round trip, two independent readers, clear errors, and ``hapfi synth``."""

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from hapfi_ros import cli
from hapfi_ros.alfred.bags import (
    EPISODE_TOPICS,
    BagError,
    BagWriter,
    find_episode_bags,
    iter_bag_messages,
    read_episode_bag,
    write_episode_bag,
)
from hapfi_ros.alfred.synth import load_scene_objects, render_episode
from hapfi_ros.alfred.trajectories import load_episodes

FIXTURE_ALFRED = Path(__file__).parent / "fixtures" / "alfred"


@pytest.fixture(scope="module")
def episode():
    source = load_episodes(FIXTURE_ALFRED, "valid_seen")[0]
    return render_episode(source, seed=2, size=48, failure_rate=1.0, scene_objects={})


@pytest.fixture(scope="module")
def bag(episode, tmp_path_factory):
    return write_episode_bag(tmp_path_factory.mktemp("bags") / "episode", episode)


@dataclass
class McapMessage:
    topic: str
    log_time_ns: int
    ros_msg: object


def assert_same_episode(read, written):
    assert read.metadata == written.metadata and read.instruction == written.instruction
    assert len(read.steps) == len(written.steps)
    for a, b in zip(read.steps, written.steps, strict=True):
        assert (a.step, a.stamp_ns, a.detections, a.expert, a.recovery) == (
            b.step, b.stamp_ns, b.detections, b.expert, b.recovery)
        assert np.array_equal(a.image, b.image)


def test_round_trip_equals_what_was_written(bag, episode):
    assert episode.metadata["failures"], "the fixture episode should carry an injected failure"
    assert_same_episode(read_episode_bag(bag), episode)
    assert find_episode_bags(bag) == [bag] and find_episode_bags(bag.parent) == [bag]


def test_two_independent_readers_agree(bag, episode):
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([bag], default_typestore=typestore) as reader:
        assert {c.topic for c in reader.connections} == EPISODE_TOPICS
        rosbags_messages = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    with next(bag.glob("*.mcap")).open("rb") as stream:
        mcap_messages = [McapMessage(channel.topic, message.log_time, decoded) for _, channel, message, decoded
                         in make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    assert len(mcap_messages) == len(rosbags_messages) == len(list(iter_bag_messages(bag)))
    for (topic, stamp, ours), theirs in zip(rosbags_messages, mcap_messages, strict=True):
        assert (topic, stamp) == (theirs.topic, theirs.log_time_ns)
        if topic == "camera/image_raw":
            assert bytes(ours.data) == bytes(theirs.ros_msg.data) and ours.encoding == theirs.ros_msg.encoding == "rgb8"
            assert ours.header.stamp.sec == theirs.ros_msg.header.stamp.sec
        else:
            assert ours.data == theirs.ros_msg.data
    experts = [json.loads(m.ros_msg.data) for m in mcap_messages if m.topic == "alfred/expert_subgoal"]
    assert [(e["episode"], e["step"]) for e in experts] == [(episode.episode_id, s.step) for s in episode.steps]
    assert [e.get("recovery", False) for e in experts] == [s.recovery for s in episode.steps]
    executed = [(m.log_time_ns, json.loads(m.ros_msg.data)) for m in mcap_messages if m.topic == "hapfi/executed"]
    assert len(executed) == len(episode.steps) - 1
    for (stamp, report), step in zip(executed, episode.steps[1:], strict=True):
        assert stamp < step.stamp_ns and report["success"] is (not step.recovery)
        assert set(report) == {"action", "object", "receptacle", "success", "stamp", "episode", "step"}


def test_missing_corrupt_and_truncated_bags_give_bag_error(bag, tmp_path):
    with pytest.raises(BagError, match="no bag"):
        read_episode_bag(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="metadata.yaml"):
        read_episode_bag(tmp_path / "empty")
    with pytest.raises(BagError, match="no rosbag2 folders"):
        find_episode_bags(tmp_path / "empty")
    for name, cut in (("truncated", 0.5), ("corrupt", None)):
        damaged = tmp_path / name
        damaged.mkdir()
        (damaged / "metadata.yaml").write_bytes((bag / "metadata.yaml").read_bytes())
        data = next(bag.glob("*.mcap")).read_bytes()
        damaged_data = data[:int(len(data) * cut)] if cut else data[:64] + bytes(200) + data[264:]
        (damaged / next(bag.glob("*.mcap")).name).write_bytes(damaged_data)
        with pytest.raises(BagError, match=str(damaged)):
            read_episode_bag(damaged)


def test_bag_missing_a_topic_gives_bag_error(episode, tmp_path):
    with BagWriter(tmp_path / "partial") as writer:
        writer.write_string("alfred/episode", json.dumps(episode.metadata), 1)
        writer.write_image("camera/image_raw", episode.steps[0].image, 10)
        writer.close()
    with pytest.raises(BagError, match="missing topic.*alfred/expert_subgoal.*detections"):
        read_episode_bag(tmp_path / "partial")
    with pytest.raises(BagError, match="already exists"):
        BagWriter(tmp_path / "partial")


def test_hapfi_synth_writes_readable_deterministic_bags(tmp_path, capsys):
    scenes = Path(__file__).resolve().parents[1].parent / "shared/data/alfred/scene_objects.json"
    args = ["synth", "--alfred-dir", str(FIXTURE_ALFRED), "--split", "valid_seen", "--limit", "2",
            "--size", "40", "--failure-rate", "1", "--seed", "5", "--json"]
    if not scenes.exists():
        args += ["--scene-objects", str(write_scene_objects(tmp_path))]
    assert cli.main([*args, "--out", str(tmp_path / "a")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["bags"] == 2 and summary["failures"] >= 2
    assert cli.main([*args, "--out", str(tmp_path / "b"), "--grid", str(tmp_path / "grid.png")]) == 0
    grid = cv2.imread(str(tmp_path / "grid.png"))
    assert grid.shape == (2 * 40, 4 * 40, 3)
    first, second = find_episode_bags(tmp_path / "a"), find_episode_bags(tmp_path / "b")
    assert [p.name for p in first] == [p.name for p in second] and ":" not in first[0].name
    for a, b in zip(first, second, strict=True):
        assert_same_episode(read_episode_bag(a), read_episode_bag(b))
    assert cli.main([*args, "--out", str(tmp_path / "a")]) == 2
    assert "already holds bags" in capsys.readouterr().err


def write_scene_objects(folder: Path) -> Path:
    path = folder / "scene_objects.json"
    path.write_text(json.dumps({}))
    return path


def test_scene_objects_default_to_the_file_beside_the_alfred_data(tmp_path):
    (tmp_path / "scene_objects.json").write_text(json.dumps({"FloorPlan1": ["Apple"]}))
    archive = tmp_path / "alfred-json_2.1.0-valid_seen.tar.xz"
    assert load_scene_objects(alfred_dir=archive) == {"FloorPlan1": ["Apple"]}
    given = tmp_path / "other.json"
    given.write_text(json.dumps({"FloorPlan2": []}))
    assert load_scene_objects(given, alfred_dir=archive) == {"FloorPlan2": []}


def test_scene_objects_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_scene_objects(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    with pytest.raises(ValueError, match="floor plan"):
        load_scene_objects(bad)
