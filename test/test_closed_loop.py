"""Closed loop: the planner and ``alfred_sim`` as separate processes over real Fast DDS, step for step what
``hapfi rollout`` does offline; the plan bag read back by mcap's own reader; episode bags that carry their
ALFRED episode; ``hapfi score`` on closed-loop recordings.

The planner runs the shipped ``models/hapfi-full`` with its default parameters on its own ROS_DOMAIN_ID.
"""

from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from hapfi_ros import cli
from hapfi_ros.alfred.bags import BagError, BagWriter, executable_episodes, find_episode_bags, write_episode_bag
from hapfi_ros.alfred.executor import EpisodeRun
from hapfi_ros.alfred.synth import render_episode
from hapfi_ros.alfred.trajectories import Episode, load_episodes, spread_over_task_types
from hapfi_ros.closed_loop import CheckpointRollout, make_closed_loop_planner, rollout
from hapfi_ros.errors import InvalidInput
from hapfi_ros.evaluation.outcomes import summarize
from hapfi_ros.evaluation.recording import PlanPairer
from hapfi_ros.paths import find_shipped_model, find_shipped_path
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.topics import EPISODE, EXECUTED, OUTCOME, SUBGOAL

from .conftest import FIXTURE_ALFRED, ROOM
from .ros_helpers import (
    BIN,
    DOMAINS,
    HAPFI,
    PLANNER,
    needs_entry_points,
    planner_params,
    read_bag,
    ros_env,
    start_planner,
    stop_process,
    wait_for_text,
)
from .test_vision_msgs import needs_vision_msgs

SIM = BIN / "alfred_sim"
BUNDLED = find_shipped_path("bags")
pytestmark = needs_entry_points(PLANNER, SIM)


@pytest.fixture(scope="module")
def planner(tmp_path_factory):
    """The shipped planner with the default parameters, on its own domain."""
    tmp_path = tmp_path_factory.mktemp("planner")
    env, log = ros_env(tmp_path, next(DOMAINS)), tmp_path / "planner.log"
    process = start_planner(env, planner_params(tmp_path / "params.yaml", find_shipped_model("hapfi-full")), log)
    try:
        yield {"env": env, "log": log}
    finally:
        assert stop_process(process) == 0 and "Traceback" not in log.read_text(), log.read_text()


def read_mcap(folder: Path) -> list[tuple[str, dict]]:
    """(topic, JSON) of every message, read by the mcap library and its ROS 2 decoder (not rosbags)."""
    with next(folder.glob("*.mcap")).open("rb") as stream:
        return [(channel.topic, json.loads(decoded.data)) for _, channel, _, decoded
                in make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]


class RecordedRollout(CheckpointRollout):
    """A checkpoint closed loop that keeps the sub-goals each episode executed."""

    def begin(self, episodes) -> None:
        super().begin(episodes)
        self.executed_subgoals: list[list[SubGoal]] = [[] for _ in episodes]

    def executed(self, index: int, subgoal: SubGoal, success: bool, reason: str = "") -> None:
        self.executed_subgoals[index].append(subgoal)
        super().executed(index, subgoal, success, reason)


def by_episode(messages: list[tuple[str, dict]]) -> dict[str, dict[str, list[dict]]]:
    grouped: dict[str, dict[str, list[dict]]] = {}
    for topic, data in messages:
        grouped.setdefault(data["episode"], {}).setdefault(topic, []).append(data)
    return grouped


@pytest.mark.parametrize("source", ["bundled bags", "valid_seen"])
def test_sim_over_dds_runs_what_rollout_runs_offline(source, planner, tmp_path, request):
    if source == "bundled bags":
        episodes, scenes = executable_episodes(find_episode_bags(BUNDLED))
        chosen, arguments = spread_over_task_types(episodes, 3), ["--episode", str(BUNDLED), "--limit", "3"]
    else:
        from hapfi_ros.alfred.synth import load_scene_objects

        tar = request.getfixturevalue("valid_seen_tar")
        chosen = spread_over_task_types(load_episodes(tar, "valid_seen"), 2)
        scenes = load_scene_objects()
        arguments = ["--alfred-dir", str(tar), "--limit", "2"]
    record = tmp_path / "closed_loop"
    result = subprocess.run([str(SIM), *arguments, "--failure-rate", "1", "--seed", "5", "--record", str(record),
                             "--timeout", "30"], env=planner["env"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    offline = RecordedRollout(str(find_shipped_model("hapfi-full")))
    outcomes = rollout(chosen, offline, 5, 1.0, scenes, 300, progress=False)
    assert sum(outcome["failures_injected"] for outcome in outcomes) >= 1, "no failure struck: choose another seed"

    messages = read_mcap(record)
    assert {topic for topic, _ in messages} == {EPISODE, SUBGOAL, EXECUTED, OUTCOME}
    recorded = by_episode(messages)
    assert list(recorded) == [episode.episode_id for episode in chosen]
    for episode, outcome, subgoals in zip(chosen, outcomes, offline.executed_subgoals, strict=True):
        topics = recorded[episode.episode_id]
        (metadata,), (online_outcome,) = topics[EPISODE], topics[OUTCOME]
        assert Episode.from_metadata(metadata) == episode and metadata["seed"] == 5
        assert online_outcome == outcome
        plans = topics[SUBGOAL]
        assert [plan["step"] for plan in plans] == list(range(outcome["steps"]))
        assert [SubGoal.from_dict(plan) for plan in plans] == subgoals, episode.episode_id
        # The reports say what a fresh run of the same world does with the same sub-goals; none for the last.
        run = EpisodeRun(episode, 5, 1.0, scenes, 300)
        expected = [run.execute(subgoal) for subgoal in subgoals][:-1]
        reports = topics[EXECUTED]
        assert [(r["step"], r["success"], r.get("reason")) for r in reports] == [
            (e["step"], e["success"], e.get("reason")) for e in expected]
        assert [SubGoal.from_dict(report) for report in reports] == subgoals[:-1]
    for outcome in outcomes:
        assert f"{outcome['episode']}: " in result.stdout
    assert f"recorded {len(chosen)} episodes ({sum(o['steps'] for o in outcomes)} steps)" in result.stdout

    score = subprocess.run([str(HAPFI), "score", str(record), "--json"], capture_output=True, text=True, timeout=60)
    assert score.returncode == 0, score.stderr
    assert "closed loop" in score.stdout and "Recovery %" in score.stdout and "Actions" not in score.stdout
    assert json.loads(score.stdout.strip().splitlines()[-1])["closed_loop"] == summarize(outcomes)


@needs_vision_msgs
def test_a_closed_loop_with_vision_msgs_detections_runs_what_rollout_runs(tmp_path):
    env = ros_env(tmp_path, next(DOMAINS))
    params = planner_params(tmp_path / "params.yaml", find_shipped_model("hapfi-full"), detections_format="vision_msgs")
    planner = start_planner(env, params, tmp_path / "planner.log")
    try:
        sim = subprocess.run([str(SIM), "--episode", str(BUNDLED), "--limit", "2", "--failure-rate", "1", "--seed", "5",
                              "--detections-format", "vision_msgs", "--record", str(tmp_path / "closed_loop"),
                              "--timeout", "30"], env=env, capture_output=True, text=True, timeout=300)
    finally:
        assert stop_process(planner) == 0, (tmp_path / "planner.log").read_text()
    assert sim.returncode == 0, sim.stderr[-3000:]
    episodes, scenes = executable_episodes(find_episode_bags(BUNDLED))
    outcomes = rollout(spread_over_task_types(episodes, 2), CheckpointRollout(str(find_shipped_model("hapfi-full"))),
                       5, 1.0, scenes, 300, progress=False)
    assert [data for topic, data in read_mcap(tmp_path / "closed_loop") if topic == OUTCOME] == outcomes


def test_ctrl_c_mid_run_leaves_a_valid_bag_with_every_episode_so_far(planner, tmp_path):
    record, log = tmp_path / "closed_loop", tmp_path / "sim.log"
    with log.open("w") as out:
        sim = subprocess.Popen([str(SIM), "--episode", str(BUNDLED), "--failure-rate", "0.5", "--record",
                                str(record), "--timeout", "30"], env=planner["env"], stdout=out,
                               stderr=subprocess.STDOUT)
    wait_for_text(log, "failure(s) injected", 60, sim)  # the first episode's outcome
    sim.send_signal(signal.SIGINT)
    assert sim.wait(timeout=15) == 130, log.read_text()
    output = log.read_text()
    assert "stopped by SIGINT" in output and "Traceback" not in output
    messages = read_bag(record)  # rosbags' AnyReader
    assert messages[0][0] == EPISODE
    outcomes = [json.loads(text) for topic, _, text in messages if topic == OUTCOME]
    assert 1 <= len(outcomes) < len(find_episode_bags(BUNDLED))
    assert f"recorded {len(outcomes)} episodes" in output
    for episode, topics in by_episode(read_mcap(record)).items():
        steps = [plan["step"] for plan in topics.get(SUBGOAL, [])]
        assert steps == list(range(len(steps))), episode


def test_bags_without_their_episode_are_refused_before_ros_starts(fixture_episodes, tmp_path):
    rendered = render_episode(fixture_episodes[0], seed=0, size=32, scene_objects={})
    del rendered.metadata["plan"]
    write_episode_bag(tmp_path / "old", rendered)
    result = subprocess.run([str(SIM), "--episode", str(tmp_path / "old")], env=ros_env(tmp_path, next(DOMAINS)),
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "render it again with hapfi synth" in result.stderr
    assert "Traceback" not in result.stderr
    bad_rate = subprocess.run([str(SIM), "--episode", str(BUNDLED), "--failure-rate", "2"],
                              env=ros_env(tmp_path, next(DOMAINS)), capture_output=True, text=True, timeout=60)
    assert bad_rate.returncode == 2 and "failure rate must be between 0 and 1" in bad_rate.stderr


def test_episode_metadata_rebuilds_the_episode(fixture_episodes) -> None:
    navigate_to_objects = load_episodes(FIXTURE_ALFRED, "train", "object")
    for episode in [*fixture_episodes, *navigate_to_objects]:
        rebuilt = Episode.from_metadata(json.loads(json.dumps(episode.metadata("synthetic"))))
        assert rebuilt == episode and rebuilt.pddl_params == episode.pddl_params
    metadata = fixture_episodes[0].metadata()
    with pytest.raises(InvalidInput, match="no plan and pddl_params"):
        Episode.from_metadata({key: value for key, value in metadata.items() if key != "plan"})
    with pytest.raises(InvalidInput, match="bad alfred/episode metadata"):
        Episode.from_metadata({**metadata, "plan": [{"action": "Stop"}]})


def test_a_rendered_bag_runs_the_closed_loop_of_its_episode(fixture_episodes, tmp_path) -> None:
    """Its metadata carries the episode and the floor plan's objects: the same world, frames and outcome."""
    episode = fixture_episodes[1]
    bag = write_episode_bag(tmp_path / "bag", render_episode(episode, 0, 32, 0.5, {episode.floor_plan: ROOM}))
    (from_bag,), scenes = executable_episodes([bag])
    assert from_bag == episode and scenes == {episode.floor_plan: ROOM}
    runs = [EpisodeRun(e, 3, 1.0, {episode.floor_plan: ROOM}, 32) for e in (episode, from_bag)]
    for subgoal in episode.subgoals:
        first, second = (run.observation() for run in runs)
        assert (first.image == second.image).all() and first.detections == second.detections
        assert runs[0].execute(subgoal) == runs[1].execute(subgoal)
    assert runs[0].outcome() == runs[1].outcome()
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError):
        executable_episodes([tmp_path / "empty"])


def test_score_reports_the_task_outcomes_of_a_closed_loop_recording(fixture_episodes, scenes, tmp_path,
                                                                    capsys) -> None:
    outcomes = rollout(fixture_episodes, make_closed_loop_planner(planner="expert"), 1, 1.0, scenes, 32, progress=False)
    with BagWriter(tmp_path / "closed_loop") as bag:
        for time_ns, (episode, outcome) in enumerate(zip(fixture_episodes, outcomes, strict=True)):
            bag.write_string(EPISODE, json.dumps(episode.metadata("synthetic")), time_ns)
            bag.write_string(SUBGOAL, SubGoal("Stop").to_json(episode=episode.episode_id, step=0), time_ns)
            bag.write_string(OUTCOME, json.dumps(outcome), time_ns)
    assert cli.main(["score", str(tmp_path / "closed_loop"), "--json"]) == 0
    out = capsys.readouterr().out
    assert "per task type" in out and "Actions" not in out
    result = json.loads(out.strip().splitlines()[-1])
    assert result["closed_loop"] == summarize(outcomes) and result["bags"] == 1
    with pytest.raises(InvalidInput, match="without task_type"):
        PlanPairer().add(OUTCOME, json.dumps({key: value for key, value in outcomes[0].items() if key != "task_type"}))


def test_world_is_chosen_by_rollout_and_alfred_sim(valid_seen_tar, tmp_path, capsys) -> None:
    """``--world``: the scene world's places are the room's instances, the plan world's its classes; an
    unknown world is refused; alfred_sim passes it to its runs."""
    import argparse

    from hapfi_ros.cameras import DEFAULT_SCENE_STYLE, IDENTITY_CAMERA
    from hapfi_ros.nodes.alfred_sim import episode_runs

    places = {}
    for world in ("scene", "plan"):
        trace = tmp_path / f"{world}.jsonl"
        code = cli.main(["rollout", "--planner", "expert", "--alfred-dir", str(valid_seen_tar), "--limit", "2",
                         "--size", "32", "--workers", "1", "--world", world, "--trace", str(trace), "--json"])
        result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert code == 0 and result["world"] == world and result["success_rate"] == 100.0
        places[world] = {step["place"] for line in trace.read_text().splitlines()
                         for step in json.loads(line)["steps"]}
    assert all("|" in place for place in places["scene"]) and not any("|" in place for place in places["plan"])
    assert cli.main(["rollout", "--planner", "expert", "--alfred-dir", str(valid_seen_tar), "--limit", "1",
                     "--world", "room"]) == 2
    assert "unknown world 'room'" in capsys.readouterr().err
    options = argparse.Namespace(alfred_dir=str(valid_seen_tar), episode=None, split="valid_seen", limit=2,
                                 scene_objects=None, seed=0, failure_rate=0.0, size=32, step_limit=None,
                                 camera=IDENTITY_CAMERA, scene_style=DEFAULT_SCENE_STYLE, world="plan")
    assert [run.world for run in episode_runs(options)] == ["plan", "plan"]
    options.world = None
    assert [run.world for run in episode_runs(options)] == ["scene", "scene"]
