"""Issue 7 across processes over real Fast DDS: bad input, load, restarts, signals, damaged bags and checkpoints.

A :class:`~test.ros_helpers.Robot` (an rclpy node in this process, its own context and domain) plays
the robot's side against planner processes started from the entry point with a tiny random
checkpoint. What test_nodes.py covers already (a player SIGTERM mid-recording, a player with no
planner, a missing episode, a garbage metadata.yaml, a missing checkpoint folder) is not repeated.
"""

from __future__ import annotations

import json
import signal
import subprocess

import numpy as np
import pytest

from hapfi_ros.alfred.bags import BagWriter, read_episode_bag, write_episode_bag
from hapfi_ros.alfred.synth import render_episode
from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.model.checkpoint import load_checkpoint
from hapfi_ros.ros_io import parse_detections
from hapfi_ros.topics import CAMERA, EPISODE, EXPERT_SUBGOAL, INSTRUCTION, SUBGOAL

from .conftest import FIXTURE_ALFRED
from .ros_helpers import (
    DOMAINS,
    HAPFI,
    NS_PER_S,
    PLANNER,
    PLAYER,
    STEP_LOGS,
    Robot,
    detections_json,
    drive_load,
    image_message,
    needs_entry_points,
    planner_params,
    read_bag,
    ros_env,
    rss_mib,
    start_planner,
    stop_process,
    tiny_checkpoint,
    wait_for_text,
)

pytestmark = needs_entry_points(PLANNER, PLAYER)
LOAD_FRAMES = 1000
PICKUP = {"action": "PickupObject", "object": "Apple", "receptacle": "empty"}
RNG = np.random.default_rng(7)


def s(seconds: float) -> int:
    return int(seconds * NS_PER_S)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("checkpoint") / "tiny-full")


@pytest.fixture(scope="module")
def planner(tmp_path_factory, checkpoint):
    """One planner process (reliable camera, 3 s frame timeout: generous on a loaded machine) and its robot."""
    tmp_path = tmp_path_factory.mktemp("planner")
    env = ros_env(tmp_path, next(DOMAINS))
    params = planner_params(tmp_path / "params.yaml", checkpoint, history_length=2, frame_timeout_s=3.0,
                            image_reliability="reliable")
    log = tmp_path / "planner.log"
    process = start_planner(env, params, log)
    robot = Robot(int(env["ROS_DOMAIN_ID"]))
    try:
        robot.wait_for_planner()
        yield {"process": process, "env": env, "log": log, "robot": robot, "params": params}
    finally:
        robot.close()
        returncode = stop_process(process)
    assert returncode == 0, log.read_text()
    assert "Traceback" not in log.read_text()


@pytest.fixture(scope="module")
def episode_bags(tmp_path_factory) -> dict[str, object]:
    """A long episode bag rendered from the repository's ALFRED fixtures."""
    episodes = load_episodes(FIXTURE_ALFRED, "train", "location")
    longest = max(episodes, key=lambda episode: len(episode.steps))
    root = tmp_path_factory.mktemp("episode_bags")
    return {"long": write_episode_bag(root / "long", render_episode(longest, seed=0, size=32)),
            "steps": len(longest.steps)}


def counters(diagnostics: dict[str, str]) -> dict[str, int]:
    keys = ("inputs_rejected", "out_of_order_frames", "unknown_labels", "steps_planned", "frames_received",
            "frames_dropped", "stale_frame_steps")
    return {key: int(diagnostics[key]) for key in keys}


def test_bad_input_on_every_topic_is_counted_and_never_planned_from(planner):
    from sensor_msgs.msg import Image

    robot, log = planner["robot"], planner["log"]
    before = counters(robot.fresh_diagnostics(lambda d: True, 5))
    robot.replies.clear()
    rejected = 0

    def paced(publish, *args) -> None:
        publish(*args)
        robot.spin(0.05)  # the camera subscription keeps 2 messages: never let bad ones pile up

    # Executed report before any instruction (this planner has had none yet).
    paced(robot.report, PICKUP, s(1))
    rejected += 1
    for text in ("", "  \n\t ", "x" * 20000):
        paced(robot.text, robot.instruction_pub, text)
        rejected += 1
    paced(robot.text, robot.instruction_pub, "Lege den Apfel in den Kühlschrank — 冷蔵庫 🍎")
    rgb = RNG.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    bad_images = [image_message(rgb, s(10), "rgba8"), image_message(np.zeros((1, 9000, 1), np.uint8), s(10), "mono8"),
                  Image(height=0, width=0, encoding="rgb8", step=0), Image(height=48, width=64, encoding="rgb8",
                                                                         step=5, data=rgb.tobytes()),
                  Image(height=48, width=64, encoding="rgb8", step=192, data=bytes(100))]
    for message in bad_images:  # encoding, huge, zero size, step and data not matching width x height
        paced(robot.image_pub.publish, message)
        rejected += 1
    nan_score = detections_json(s(10), 64, 48, [{"label": "Apple", "score": float("nan"), "bbox": [0, 0, 5, 5]}])
    for text in ("{not json", "[1, 2]", json.dumps({"stamp": {"sec": 10}, "height": 48}), nan_score,
                 detections_json(s(10), 64, 48, [{"label": "Apple", "bbox": [9, 9, 1, 1]}]),
                 detections_json(s(10), 64, 48, [{"label": "Apple", "bbox": [0, 0, 1, 1]}] * 1001),
                 detections_json(s(10), 64, 48) + " " * (1 << 20)):
        paced(robot.text, robot.detections_pub, text)
        rejected += 1
    robot.spin(0.3)
    assert robot.replies == []  # step 0 waits: nothing above is a frame
    # A good frame with an unknown label and a box reaching outside the image answers step 0.
    paced(robot.frame, s(10), rgb, [{"label": "Unicorn", "score": 1.0, "bbox": [0, 0, 5, 5]},
                                   {"label": "Apple", "score": 1.0, "bbox": [-40, -40, 500, 500]}])
    robot.wait_until(lambda: len(robot.replies) == 1, 20, "step 0")
    paced(robot.frame, s(12), rgb)
    paced(robot.frame, s(11), rgb)  # out of order: older than the newest frame since the instruction
    paced(robot.report, PICKUP, s(10.5))
    robot.wait_until(lambda: len(robot.replies) == 2, 20, "step 1")
    for text in ("{oops", json.dumps({"action": "PickupObject", "object": "Unicorn", "stamp": {"sec": 13}}),
                 json.dumps({**PICKUP, "stamp": {"sec": 10, "nanosec": 500_000_000}})):  # the duplicate
        paced(robot.text, robot.executed_pub, text)
        rejected += 1
    paced(robot.frame, s(13), rgb)
    robot.spin(0.3)
    assert len(robot.replies) == 2  # no report was accepted, no step planned
    paced(robot.report, PICKUP, s(13.5))
    paced(robot.frame, s(14), rgb)
    robot.wait_until(lambda: len(robot.replies) == 3, 20, "step 2")
    assert [(reply["step"], reply["stamp"]["sec"], "stale_frame" in reply) for reply in robot.replies] == [
        (0, 10, False), (1, 12, False), (2, 14, False)]
    after = counters(robot.fresh_diagnostics(lambda d: int(d["steps_planned"]) >= before["steps_planned"] + 3, 5))
    delta = {key: after[key] - before[key] for key in after}
    assert (delta["inputs_rejected"], delta["out_of_order_frames"], delta["unknown_labels"]) == (rejected, 1, 1)
    assert delta["steps_planned"] == 3 and delta["stale_frame_steps"] == 0
    text = log.read_text()
    for topic in ("/camera/image_raw", "/detections"):  # one warning per topic per 5 s, not one per message
        assert text.count(f"rejected a message on {topic}") == 1, text
    assert "rejected a message on /instruction: instruction is empty" in text
    assert "rejected a message on /hapfi/executed" in text
    assert planner["process"].poll() is None and "Traceback" not in text


def test_load_every_report_is_answered_once_and_drops_are_counted(planner):
    robot = planner["robot"]
    before = counters(robot.fresh_diagnostics(lambda d: True, 5))
    rss_before = rss_mib(planner["process"].pid)
    result = drive_load(robot, LOAD_FRAMES, size=300)
    after = counters(robot.fresh_diagnostics(lambda d: int(d["steps_planned"]) >= before["steps_planned"]
                                             + result["reports"] + 1, 10))
    rss_after = rss_mib(planner["process"].pid)
    steps = [reply["step"] for reply in result["replies"]]
    assert steps == list(range(result["reports"] + 1)), steps  # every report answered, exactly once, in order
    assert result["reports"] >= LOAD_FRAMES // 60
    received = after["frames_received"] - before["frames_received"]
    print(f"\nload: {LOAD_FRAMES} frames published in {result['published_s']:.1f} s, {received} received by the "
          f"planner, {after['frames_dropped'] - before['frames_dropped']} dropped unpaired, "
          f"{result['reports']} reports, {after['steps_planned'] - before['steps_planned']} steps, "
          f"{after['stale_frame_steps'] - before['stale_frame_steps']} stale; planner RSS {rss_before:.0f} -> "
          f"{rss_after:.0f} MiB")
    assert 0 < received <= LOAD_FRAMES
    assert after["inputs_rejected"] == before["inputs_rejected"]
    stamps = [reply["stamp"]["sec"] * NS_PER_S + reply["stamp"]["nanosec"] for reply in result["replies"]]
    assert stamps == sorted(stamps)  # later steps never answered from older frames
    # 1,000 frames of 270 kB went through; keeping them would take > 250 MiB.
    assert rss_after - rss_before < 100, (rss_before, rss_after)


def test_a_flood_of_executed_reports_is_answered_report_by_report_and_the_planner_recovers(planner):
    """400 valid reports far faster than inference: DDS holds them (reliable, keep all) while the planner
    plans; each opens exactly one step, answered once, in order; then the planner plans normally."""
    robot = planner["robot"]
    rgb = RNG.integers(0, 256, (40, 40, 3), dtype=np.uint8)
    robot.text(robot.instruction_pub, "Slice the bread.")
    robot.spin(0.2)
    robot.replies.clear()
    robot.frame(s(1), rgb)
    robot.wait_until(lambda: len(robot.replies) == 1, 20, "step 0")
    before = counters(robot.fresh_diagnostics(lambda d: True, 5))
    for index in range(400):
        robot.report(PICKUP, s(2) + index * 1000)
        robot.executor.spin_once(timeout_sec=0)
    diagnostics = robot.fresh_diagnostics(lambda d: d["step"] == "400", 60)  # every report taken
    after = counters(diagnostics)
    steps = [reply["step"] for reply in robot.replies]
    assert steps == sorted(set(steps)) and after["inputs_rejected"] == before["inputs_rejected"]
    # Drained: the last open request is answered (stale, after frame_timeout_s) and nothing waits.
    last = int(robot.fresh_diagnostics(lambda d: d["waiting_for_frame"] == "False", 20)["step"])
    robot.wait_until(lambda: robot.replies[-1]["step"] == last, 20, "the flood's last step")
    robot.report(PICKUP, s(2.9))
    robot.frame(s(3), rgb)
    robot.wait_until(lambda: robot.replies[-1]["step"] == last + 1, 20, "a normal step after the flood")
    assert robot.replies[-1]["stamp"]["sec"] == 3 and "stale_frame" not in robot.replies[-1]
    assert planner["process"].poll() is None


def test_planner_restart_mid_episode_starts_the_episode_over(tmp_path, checkpoint):
    """The restarted planner hears the latched instruction and episode again and answers the next frame as
    step 0 with an empty history (past frames and sub-goals are gone): exactly a fresh episode."""
    from hapfi_ros.streaming import StreamingPlanner

    env = ros_env(tmp_path, next(DOMAINS))
    params = planner_params(tmp_path / "params.yaml", checkpoint, history_length=2, image_reliability="reliable")
    log = tmp_path / "planner.log"
    first = start_planner(env, params, log)
    robot = Robot(int(env["ROS_DOMAIN_ID"]))
    frames = [RNG.integers(0, 256, (40, 40, 3), dtype=np.uint8) for _ in range(3)]
    instruction = "Put a clean apple on the table."
    try:
        robot.wait_for_planner()
        robot.text(robot.episode_pub, json.dumps({"episode": "trial_R:0", "instruction": instruction}))
        robot.text(robot.instruction_pub, instruction)
        robot.spin(0.3)
        robot.frame(s(1), frames[0])
        robot.wait_until(lambda: len(robot.replies) == 1, 20, "step 0")
        robot.report(PICKUP, s(1.5))
        robot.frame(s(2), frames[1])
        robot.wait_until(lambda: len(robot.replies) == 2, 20, "step 1")
        assert stop_process(first, signal.SIGINT) == 0, log.read_text()  # Ctrl-C
        second = start_planner(env, params, log)
        try:
            robot.wait_for_planner()
            robot.wait_until(lambda: log.read_text().count("new instruction") == 2, 20, "instruction again")
            robot.frame(s(3), frames[2])
            robot.wait_until(lambda: len(robot.replies) == 3, 20, "step 0 after the restart")
            robot.report(PICKUP, s(3.5))
            robot.frame(s(4), frames[0])
            robot.wait_until(lambda: len(robot.replies) == 4, 20, "step 1 after the restart")
        finally:
            assert stop_process(second, signal.SIGTERM) == 0, log.read_text()
    finally:
        robot.close()
    assert [(reply["episode"], reply["step"]) for reply in robot.replies] == [
        ("trial_R:0", 0), ("trial_R:0", 1), ("trial_R:0", 0), ("trial_R:0", 1)]
    model, tokenizer, _ = load_checkpoint(checkpoint)
    fresh = StreamingPlanner(model, tokenizer, history_length=2, score_threshold=0.3)
    fresh.reset(instruction)
    detections = parse_detections(detections_json(s(3), 40, 40))
    expected = fresh.step(rgb=frames[2], detections=detections.as_list(), width=40, height=40)
    restarted = robot.replies[2]
    assert restarted["action"] == expected.subgoal.action and restarted["object"] == expected.subgoal.object
    assert restarted["scores"] == pytest.approx({k: float(v) for k, v in expected.scores.items()}, abs=2e-4)
    assert "Traceback" not in log.read_text()


def test_sigterm_to_the_planner_during_a_recording_leaves_every_step_so_far(tmp_path, checkpoint, episode_bags):
    env = ros_env(tmp_path, next(DOMAINS))
    params = planner_params(tmp_path / "params.yaml", checkpoint, image_reliability="reliable")
    planner_log, player_log, record = tmp_path / "planner.log", tmp_path / "player.log", tmp_path / "plans"
    process = start_planner(env, params, planner_log)
    with player_log.open("w") as out:
        player = subprocess.Popen([str(PLAYER), "--episode", str(episode_bags["long"]), "--record", str(record),
                                   "--timeout", "5", "--ros-args", *STEP_LOGS],
                                  env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_for_text(player_log, "step 1: planned", 60, player)
        assert stop_process(process, signal.SIGTERM) == 0, planner_log.read_text()
        assert player.wait(timeout=30) == 2
    finally:
        if player.poll() is None:
            player.kill()
    output = player_log.read_text()
    assert "no answer from the planner" in output and "Traceback" not in output
    assert "Traceback" not in planner_log.read_text()
    messages = read_bag(record)
    plans = [json.loads(text)["step"] for topic, _, text in messages if topic == SUBGOAL]
    experts = [json.loads(text)["step"] for topic, _, text in messages if topic == EXPERT_SUBGOAL]
    assert plans == experts == list(range(len(plans))) and 2 <= len(plans) < episode_bags["steps"]
    assert f"recorded {len(plans)} steps" in output


def test_ctrl_c_to_the_player_during_a_recording_leaves_every_step_so_far(planner, episode_bags, tmp_path):
    record, log = tmp_path / "plans", tmp_path / "player.log"
    with log.open("w") as out:
        player = subprocess.Popen([str(PLAYER), "--episode", str(episode_bags["long"]), "--record", str(record),
                                   "--timeout", "20", "--ros-args", *STEP_LOGS],
                                  env=planner["env"], stdout=out, stderr=subprocess.STDOUT)
    wait_for_text(log, "step 1: planned", 60, player)
    assert stop_process(player, signal.SIGINT) == 128 + signal.SIGINT, log.read_text()
    output = log.read_text()
    assert "stopped by SIGINT" in output and "Traceback" not in output
    messages = read_bag(record)
    plans = [json.loads(text)["step"] for topic, _, text in messages if topic == SUBGOAL]
    experts = [json.loads(text)["step"] for topic, _, text in messages if topic == EXPERT_SUBGOAL]
    assert messages[0][0] == EPISODE and plans == experts == list(range(len(plans))) and len(plans) >= 2


def test_damaged_bags_fail_with_a_clear_message_and_exit_code_2(tmp_path, episode_bags):
    env = ros_env(tmp_path, next(DOMAINS))
    long_bag = episode_bags["long"]
    mcap = next(long_bag.glob("*.mcap"))
    data = mcap.read_bytes()
    truncated, corrupt = tmp_path / "truncated", tmp_path / "corrupt"
    for folder, damaged in ((truncated, data[: len(data) // 2]), (corrupt, data[:64] + bytes(200) + data[264:])):
        folder.mkdir()
        (folder / "metadata.yaml").write_bytes((long_bag / "metadata.yaml").read_bytes())
        (folder / mcap.name).write_bytes(damaged)
    partial = tmp_path / "partial"
    episode = read_episode_bag(long_bag)
    with BagWriter(partial) as writer:  # an episode bag without detections or expert sub-goals
        writer.write_string(EPISODE, json.dumps(episode.metadata), 1)
        writer.write_string(INSTRUCTION, episode.instruction, 2)
        writer.write_image(CAMERA, episode.steps[0].image, 3)
    no_bags = tmp_path / "no_bags"
    (no_bags / "notes").mkdir(parents=True)
    cases = [([str(PLAYER), "--episode", str(truncated), "--timeout", "1"], f"cannot open bag {truncated}"),
             ([str(PLAYER), "--episode", str(corrupt), "--timeout", "1"], f"bag {corrupt} is corrupt"),
             ([str(PLAYER), "--episode", str(partial), "--timeout", "1"], "missing topic"),
             ([str(PLAYER), "--episode", str(no_bags), "--timeout", "1"], "no rosbag2 folders"),
             ([str(HAPFI), "score", str(corrupt)], f"bag {corrupt} is corrupt"),
             ([str(HAPFI), "score", str(tmp_path / "missing")], "no bag")]
    running = [(subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True),
                command, message) for command, message in cases]  # side by side: mostly import time
    for process, command, message in running:
        stdout, stderr = process.communicate(timeout=90)
        assert process.returncode == 2, (command, stdout, stderr)
        assert message in stderr and "error:" in stderr, (command, stderr)
        assert "Traceback" not in stderr + stdout, command


def test_bad_checkpoints_fail_configure_and_the_planner_stays_unconfigured(tmp_path, checkpoint, monkeypatch):
    """Missing file, config not matching the weights, wrong tensor shapes: loading refuses with the folder
    and the reason, so the configure transition fails and nothing subscribes (main() with autostart then
    exits with code 2, see test_nodes.py)."""
    import shutil

    import rclpy
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.signals import SignalHandlerOptions
    from safetensors.torch import load_file, save_file

    from hapfi_ros.nodes.planner import PlannerNode
    from hapfi_ros.nodes.planner_config import StartupError, load_planner

    def broken(name: str):
        folder = tmp_path / name
        shutil.copytree(checkpoint, folder)
        return folder

    missing = broken("missing")
    (missing / "vocab.json").unlink()
    mismatched = broken("mismatched")
    config = json.loads((mismatched / "config.json").read_text())
    (mismatched / "config.json").write_text(json.dumps({**config, "row": "lang"}))
    reshaped = broken("reshaped")
    tensors = load_file(reshaped / "model.safetensors")
    name = next(key for key, tensor in tensors.items() if key.startswith("heads.") and tensor.ndim == 2)
    tensors[name] = tensors[name][:, :-1].contiguous()
    save_file(tensors, reshaped / "model.safetensors")
    for folder, message in ((missing, "missing vocab.json"), (mismatched, "unexpected tensor"),
                            (reshaped, "wrong shape")):
        with pytest.raises(StartupError) as error:
            load_planner(str(folder), "cpu", 0, 0.0)
        text = str(error.value)
        assert message in text and str(folder) in text and "checkpoint:=<folder or shipped name>" in text, text
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_LOG_DIR", str(tmp_path / "ros_log"))
    rclpy.init(args=["planner", "--ros-args", "-p", f"checkpoint:={reshaped}", "-p", "autostart:=false"],
               domain_id=next(DOMAINS), signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = PlannerNode()
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert node.session is None and node.get_subscriptions_info_by_topic(f"/{INSTRUCTION}") == []
        node.destroy_node()
    finally:
        rclpy.shutdown()
