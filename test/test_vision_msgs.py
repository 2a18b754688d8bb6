"""Detections as vision_msgs/Detection2DArray over real Fast DDS (``detections_format: vision_msgs``).

vision_msgs is not on PyPI: these tests run where it is installed (on a ROS machine ``apt install
ros-jazzy-vision-msgs``) or where ``make ros-tools`` built it into ``.ros-ws/`` (``make test`` does that
where ``../shared/ros`` exists), and skip elsewhere, except the one that checks what the planner and the
player say without it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from hapfi_ros.nodes.messages import DETECTIONS_FORMATS, VISION_MSGS_MISSING, image_message
from hapfi_ros.paths import DEFAULT_MODEL, find_shipped_model, find_shipped_path
from hapfi_ros.topics import DETECTIONS, SUBGOAL

from .ros_helpers import (
    DOMAINS,
    HAPFI,
    NS_PER_S,
    PLANNER,
    PLAYER,
    Robot,
    import_vision_msgs,
    needs_entry_points,
    planner_params,
    read_bag,
    ros_env,
    run_player,
    start_planner,
    stop_process,
    tiny_checkpoint,
)
from .test_online_offline import SCORED

HAVE_VISION_MSGS = import_vision_msgs()
needs_vision_msgs = pytest.mark.skipif(not HAVE_VISION_MSGS, reason="vision_msgs is not importable here: "
                                       "make ros-tools builds it (from ../shared/ros)")
pytestmark = needs_entry_points(PLANNER, PLAYER)


def replay(tmp_path, detections_format: str) -> dict:
    """The bundled bags replayed through the shipped model with detections in ``detections_format``:
    (episode, step) -> the plan recorded, and ``hapfi score --json`` of the recording."""
    folder = tmp_path / detections_format
    folder.mkdir()
    env = ros_env(folder, next(DOMAINS))
    params = planner_params(folder / "params.yaml", find_shipped_model(DEFAULT_MODEL),
                            detections_format=detections_format)
    planner = start_planner(env, params, folder / "planner.log")
    try:
        player = run_player(env, "--episode", str(find_shipped_path("bags")), "--record", str(folder / "plans"),
                            "--detections-format", detections_format, "--timeout", "60", timeout=600)
    finally:
        assert stop_process(planner) == 0, (folder / "planner.log").read_text()
    assert player.returncode == 0, player.stderr[-2000:]
    plans = {}
    for topic, _, text in read_bag(folder / "plans"):
        if topic == SUBGOAL:
            plan = json.loads(text)
            plans[(plan["episode"], plan["step"])] = {key: plan[key] for key in ("action", "object", "receptacle",
                                                                                 "scores")}
    score = subprocess.run([str(HAPFI), "score", str(folder / "plans"), "--json"], capture_output=True, text=True,
                           timeout=120)
    assert score.returncode == 0, score.stderr
    return {"plans": plans, "score": json.loads(score.stdout.strip().splitlines()[-1])}


@needs_vision_msgs
def test_a_replay_with_vision_msgs_scores_exactly_what_the_json_replay_scores(tmp_path):
    results = {detections_format: replay(tmp_path, detections_format) for detections_format in DETECTIONS_FORMATS}
    json_path, vision = results["json"], results["vision_msgs"]
    assert vision["plans"] == json_path["plans"]  # every step: the same sub-goal and the same scores
    assert {key: vision["score"][key] for key in SCORED} == {key: json_path["score"][key] for key in SCORED}
    assert json_path["score"]["steps"] == len(json_path["plans"]) > 100


@needs_vision_msgs
def test_a_best_effort_detector_with_numeric_class_ids_and_bad_arrays_counted(tmp_path):
    """Class ids through label_map, a best-effort detector heard (detections_reliability), and bad
    Detection2DArray messages counted in /diagnostics as the JSON ones are."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from vision_msgs.msg import Detection2DArray

    from hapfi_ros.nodes.messages import detection2d_array

    tiny_checkpoint(tmp_path / "checkpoint")
    env = ros_env(tmp_path, next(DOMAINS))
    params = planner_params(tmp_path / "params.yaml", tmp_path / "checkpoint", detections_format="vision_msgs",
                            detections_reliability="best_effort", label_map=["7=Apple"], image_reliability="reliable")
    # The detector's own topic (the robot's node has a String publisher on detections: one type per name).
    planner = start_planner(env, params, tmp_path / "planner.log", "-r", f"{DETECTIONS}:=detector/detections")
    robot = Robot(int(env["ROS_DOMAIN_ID"]))
    detector = robot.node.create_publisher(Detection2DArray, "detector/detections",
                                           QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    rgb = np.zeros((60, 80, 3), np.uint8)

    def frame(stamp_ns: int, label: str = "7") -> None:
        robot.image_pub.publish(image_message(rgb, stamp_ns))
        detector.publish(detection2d_array({"detections": [{"label": label, "score": 0.9, "bbox": [5, 5, 40, 30]}]},
                                           stamp_ns))

    try:
        robot.wait_until(lambda: detector.get_subscription_count() and robot.instruction_pub.get_subscription_count()
                         and robot.node.count_publishers(f"/{SUBGOAL}"), 30, "planner discovered")
        robot.text(robot.instruction_pub, "Put a washed apple in the fridge.")
        robot.wait_until(lambda: robot.replies, 20, "step 0", resend=lambda: frame(1 * NS_PER_S))
        before = robot.fresh_diagnostics(lambda d: d["steps_planned"] == "1", 10)
        bad = [detection2d_array({"detections": [{"label": "7", "score": float("nan"), "bbox": [0, 0, 1, 1]}]}, 5),
               detection2d_array({"detections": [{"label": "7", "bbox": [9, 0, 1, 1]}]}, 6)]  # negative size
        bad.append(detection2d_array({"detections": [{"label": "7", "bbox": [0, 0, 1, 1]}]}, 7))
        bad[-1].detections[0].results.clear()  # no hypothesis
        for message in bad:
            detector.publish(message)
            robot.spin(0.1)
        robot.report({"action": "PickupObject", "object": "Apple", "receptacle": "empty"}, 2 * NS_PER_S)
        robot.wait_until(lambda: len(robot.replies) == 2, 20, "step 1", resend=lambda: frame(3 * NS_PER_S, "99"))
        after = robot.fresh_diagnostics(lambda d: d["steps_planned"] == "2", 10)
    finally:
        robot.close()
        assert stop_process(planner) == 0, (tmp_path / "planner.log").read_text()
    assert [reply["step"] for reply in robot.replies] == [0, 1]
    assert int(before["unknown_labels"]) == 0  # "7" is an Apple
    assert int(after["inputs_rejected"]) - int(before["inputs_rejected"]) == 3
    assert int(after["unknown_labels"]) >= 1  # "99" is in neither the label map nor the vocabulary


def test_without_vision_msgs_the_planner_and_the_player_say_so(tmp_path):
    env = ros_env(tmp_path, next(DOMAINS))
    env["PYTHONPATH"] = os.pathsep.join(path for path in env.get("PYTHONPATH", "").split(os.pathsep)
                                        if "vision_msgs" not in path)
    if subprocess.run([sys.executable, "-c", "import vision_msgs.msg"], env=env).returncode == 0:
        pytest.skip("vision_msgs is installed with the Python packages here: its absence cannot be shown")
    planner = subprocess.run([str(PLANNER), "--ros-args", "-p", "detections_format:=vision_msgs"], env=env,
                             capture_output=True, text=True, timeout=60)
    player = run_player(env, "--episode", str(find_shipped_path("bags")), "--detections-format", "vision_msgs")
    for result in (planner, player):
        assert result.returncode == 2 and VISION_MSGS_MISSING in result.stderr, result.stderr
        assert "Traceback" not in result.stderr
