"""The planner and the player as separate processes over real Fast DDS, through their entry points.

One planner (a tiny random checkpoint, parameters from a YAML file, remapped topics) serves the
module; every test that starts nodes has its own ROS_DOMAIN_ID, discovery limited to localhost, ROS
logs under tmp. Recorded bags are read back with rosbags' AnyReader.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from hapfi_ros.alfred.bags import read_episode_bag, write_episode_bag
from hapfi_ros.alfred.synth import render_episode
from hapfi_ros.topics import DIAGNOSTICS, EPISODE, EXECUTED, EXPERT_SUBGOAL, INSTRUCTION, SUBGOAL

from .ros_helpers import (
    DOMAINS,
    HAPFI,
    PLANNER,
    PLAYER,
    REMAPS,
    STEP_LOGS,
    needs_entry_points,
    read_bag,
    ros_env,
    run_player,
    tiny_checkpoint,
    wait_for_text,
)

pytestmark = needs_entry_points(PLANNER, PLAYER)


@pytest.fixture(scope="module")
def bags(tmp_path_factory, valid_seen_episodes) -> dict[str, Path]:
    """Episode bags rendered from real valid_seen episodes: a clean one, one with a failure, a long one."""
    root = tmp_path_factory.mktemp("bags")
    replay = root / "replay"
    write_episode_bag(replay / "0_clean", render_episode(valid_seen_episodes[0], seed=0, size=48))
    write_episode_bag(replay / "1_failure", render_episode(valid_seen_episodes[1], seed=0, size=48, failure_rate=1.0))
    longest = max(valid_seen_episodes[:200], key=lambda episode: len(episode.steps))
    return {"replay": replay, "long": write_episode_bag(root / "long", render_episode(longest, seed=0, size=48))}


@pytest.fixture(scope="module")
def planner(tmp_path_factory):
    """A planner process on its own domain, parameters from YAML, topics remapped."""
    tmp_path = tmp_path_factory.mktemp("planner")
    tiny_checkpoint(tmp_path / "checkpoint")
    params = tmp_path / "params.yaml"
    params.write_text("hapfi_planner:\n  ros__parameters:\n"
                      f"    checkpoint: \"{tmp_path / 'checkpoint'}\"\n    history_length: 2\n"
                      "    frame_timeout_s: 1.5\n    image_reliability: \"reliable\"\n")
    env = ros_env(tmp_path, next(DOMAINS))
    log = tmp_path / "planner.log"
    with log.open("w") as out:
        process = subprocess.Popen([str(PLANNER), "--ros-args", "--params-file", str(params), *REMAPS],
                                   env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_for_text(log, "waiting for an instruction", 60, process)
        yield {"process": process, "env": env, "log": log}
    finally:
        process.send_signal(signal.SIGINT)
        returncode = process.wait(timeout=15)
    assert returncode == 0, log.read_text()
    assert "Traceback" not in log.read_text()


def test_replay_records_every_plan_beside_the_truth(planner, bags, tmp_path):
    record = tmp_path / "plans"
    result = run_player(planner["env"], "--episode", str(bags["replay"]), "--record", str(record),
                        "--timeout", "20", "--ros-args", *REMAPS)
    assert result.returncode == 0, result.stderr
    steps = sum(len(read_episode_bag(bag).steps) for bag in bags["replay"].iterdir())
    assert "Recovery Total" in result.stdout and f"recorded {steps} steps" in result.stdout
    assert "l=2" in planner["log"].read_text()  # history_length from the YAML file
    messages = read_bag(record)
    assert {topic for topic, _, _ in messages} == {EPISODE, SUBGOAL, EXPERT_SUBGOAL}
    for bag in sorted(bags["replay"].iterdir()):
        episode = read_episode_bag(bag)
        plans = [json.loads(text) for topic, _, text in messages
                 if topic == SUBGOAL and json.loads(text)["episode"] == episode.episode_id]
        experts = [json.loads(text) for topic, _, text in messages
                   if topic == EXPERT_SUBGOAL and json.loads(text)["episode"] == episode.episode_id]
        assert [plan["step"] for plan in plans] == [step.step for step in episode.steps]
        for plan, expert, step in zip(plans, experts, episode.steps, strict=True):
            assert plan["stamp"] == {"sec": step.stamp_ns // 10**9, "nanosec": step.stamp_ns % 10**9}
            assert set(plan["scores"]) == {"action", "object", "receptacle"}
            assert plan["latency_ms"] >= plan["inference_ms"] > 0
            assert "stale_frame" not in plan
            assert (expert["step"], expert["action"], expert["object"], expert["receptacle"]) == (
                step.step, step.expert.action, step.expert.object, step.expert.receptacle)
            assert expert.get("recovery", False) == step.recovery
    score = subprocess.run([str(HAPFI), "score", str(record), "--json"], capture_output=True, text=True, timeout=60)
    assert score.returncode == 0, score.stderr
    summary = json.loads(score.stdout.strip().splitlines()[-1])
    recovery = sum(step.recovery for bag in bags["replay"].iterdir() for step in read_episode_bag(bag).steps)
    assert recovery >= 1 and (summary["steps"], summary["episodes"], summary["recovery_steps"]) == (steps, 2, recovery)
    assert summary["unanswered_steps"] == 0 and summary["unpaired_plans"] == 0


def test_bad_input_is_counted_and_a_qos_mismatch_is_logged(planner):
    """Garbage on every input leaves the planner running; a best-effort camera meets a reliable subscription."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    context = rclpy.Context()
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    rclpy.init(context=context, domain_id=int(planner["env"]["ROS_DOMAIN_ID"]))
    node = rclpy.create_node("probe", context=context)
    try:
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        diagnostics: list[dict[str, str]] = []
        node.create_subscription(DiagnosticArray, DIAGNOSTICS, lambda msg: diagnostics.extend(
            {value.key: value.value for value in status.values} for status in msg.status), 10)
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        detections = node.create_publisher(String, "rgb/detections", reliable)
        executed = node.create_publisher(String, EXECUTED, reliable)
        images = node.create_publisher(Image, "rgb/image", reliable)
        node.create_publisher(Image, "rgb/image", QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        end = time.monotonic() + 20
        while time.monotonic() < end and not any(int(d.get("inputs_rejected", 0)) >= 3 for d in diagnostics):
            detections.publish(String(data="{not json"))
            executed.publish(String(data=json.dumps({"action": "Fly", "stamp": {"sec": 1, "nanosec": 0}})))
            images.publish(Image(height=2, width=2, encoding="rgba8", step=8, data=bytes(16)))
            executor.spin_once(timeout_sec=0.2)
        assert any(int(d["inputs_rejected"]) >= 3 for d in diagnostics), diagnostics
        assert {"steps_planned", "frames_dropped", "latency_p50_ms", "latency_p99_ms"} <= set(diagnostics[-1])
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    log = planner["log"].read_text()
    assert "incompatible QoS on /rgb/image" in log and "image_reliability" in log
    assert "rejected a message on /rgb/detections" in log and "rejected a message on /hapfi/executed" in log
    assert planner["process"].poll() is None


def test_sigterm_mid_episode_leaves_a_valid_bag_with_every_step_so_far(planner, bags, tmp_path):
    record, log = tmp_path / "plans", tmp_path / "player.log"
    total = len(read_episode_bag(bags["long"]).steps)
    with log.open("w") as out:
        player = subprocess.Popen([str(PLAYER), "--episode", str(bags["long"]), "--record", str(record),
                                   "--timeout", "20", "--ros-args", *REMAPS, *STEP_LOGS],
                                  env=planner["env"], stdout=out, stderr=subprocess.STDOUT)
    wait_for_text(log, "step 1: planned", 30, player)
    player.send_signal(signal.SIGTERM)
    assert player.wait(timeout=15) == 128 + signal.SIGTERM, log.read_text()
    output = log.read_text()
    assert "stopped by SIGTERM" in output and "Traceback" not in output
    messages = read_bag(record)
    plans = [json.loads(text)["step"] for topic, _, text in messages if topic == SUBGOAL]
    experts = [json.loads(text)["step"] for topic, _, text in messages if topic == EXPERT_SUBGOAL]
    assert [topic for topic, _, _ in messages[:1]] == [EPISODE]
    assert plans == experts == list(range(len(plans))) and 2 <= len(plans) < total
    assert f"recorded {len(plans)} steps" in output


def test_player_without_a_planner_times_out_with_a_valid_bag(bags, tmp_path):
    record = tmp_path / "plans"
    started = time.monotonic()
    result = run_player(ros_env(tmp_path, next(DOMAINS)), "--episode", str(bags["replay"] / "0_clean"),
                        "--record", str(record), "--timeout", "1")
    assert result.returncode == 2 and "no planner" in result.stderr and "Traceback" not in result.stderr
    assert time.monotonic() - started < 30
    assert [topic for topic, _, _ in read_bag(record)] == [EPISODE]


def test_missing_or_corrupt_inputs_fail_with_a_clear_message(tmp_path):
    env = ros_env(tmp_path, next(DOMAINS))
    missing = run_player(env, "--episode", str(tmp_path / "nowhere"))
    assert missing.returncode == 2 and "alfred_player: error:" in missing.stderr
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "metadata.yaml").write_text("rosbag2_bagfile_information: [garbage\n")
    (corrupt / "corrupt_0.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(64))
    result = run_player(env, "--episode", str(corrupt), "--timeout", "1")
    assert result.returncode == 2 and "error:" in result.stderr and "Traceback" not in result.stderr
    planner = subprocess.run([str(PLANNER), "--ros-args", "-p", f"checkpoint:={tmp_path / 'none'}"], env=env,
                             capture_output=True, text=True, timeout=60)
    assert planner.returncode == 2 and "cannot load the checkpoint" in planner.stderr
    assert "Traceback" not in planner.stderr


def test_plan_pairer_pairs_by_episode_and_step_not_by_order():
    from hapfi_ros.errors import InvalidInput
    from hapfi_ros.evaluation.recording import PlanPairer
    from hapfi_ros.subgoal import SubGoal

    pairer = PlanPairer()
    pairer.add(EPISODE, json.dumps({"episode": "e:0", "task_type": "pick_and_place_simple"}))
    apple = SubGoal("PickupObject", "Apple")
    pairer.add(SUBGOAL, apple.to_json(episode="e:0", step=1))
    pairer.add(SUBGOAL, SubGoal("Stop").to_json(episode="e:0", step=1))  # a second answer: ignored
    pairer.add(SUBGOAL, SubGoal("Stop").to_json(episode="e:0", step=0))
    pairer.add(EXPERT_SUBGOAL, SubGoal("Navigate", "CounterTop").to_json(episode="e:0", step=0))
    pairer.add(EXPERT_SUBGOAL, apple.to_json(episode="e:0", step=1, recovery=True))
    pairer.add(EXPERT_SUBGOAL, SubGoal("Stop").to_json(episode="e:0", step=2))
    pairer.add(INSTRUCTION, "not JSON, not a plan topic")
    records = pairer.records()
    assert [(record.step, record.predicted == record.expert, record.recovery) for record in records] == [
        (0, False, False), (1, True, True)]
    assert records[0].task_type == "pick_and_place_simple"
    assert (pairer.duplicate_plans, pairer.unanswered_steps, pairer.unpaired_plans) == (1, 1, 0)
    summary = pairer.scorer().summary("recorded")
    assert (summary["steps"], summary["total"], summary["recovery_total"]) == (2, 50.0, 100.0)
    for topic, text in ((SUBGOAL, "{oops"), (SUBGOAL, '{"action": "Stop"}'),
                        (EPISODE, "[]")):
        with pytest.raises(InvalidInput):
            pairer.add(topic, text)
