"""examples/robot_loop.py: its reports parse as the planner parses them, and it runs a loop against a real
planner process (tiny random checkpoint) while a camera publishes frames, over real Fast DDS."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from hapfi_ros.ros_io import parse_executed
from hapfi_ros.topics import EXECUTED

from .ros_helpers import (
    DOMAINS,
    PLANNER,
    Robot,
    needs_entry_points,
    planner_params,
    ros_env,
    start_planner,
    stop_process,
    tiny_checkpoint,
)

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "robot_loop.py"


def load_example():
    spec = importlib.util.spec_from_file_location("robot_loop", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_reports_are_what_the_planner_parses():
    example = load_example()
    subgoal = {"episode": "e:0", "step": 4, "action": "PickupObject", "object": "Apple", "receptacle": "empty",
               "scores": {"action": 0.9, "object": 0.8, "receptacle": 0.99}}
    assert example.execute(subgoal) == (True, "")  # the stub
    report = parse_executed(json.dumps(example.executed_report(subgoal, False, "not_here", 12_500_000_000)))
    assert (report.subgoal.action, report.subgoal.object, report.step, report.success, report.refused,
            report.stamp_ns) == ("PickupObject", "Apple", 4, False, True, 12_500_000_000)
    assert not parse_executed(json.dumps(example.executed_report(subgoal, True, "", 1))).refused


@needs_entry_points(PLANNER)
def test_loop_against_a_planner(tmp_path):
    domain = next(DOMAINS)
    env = ros_env(tmp_path, domain)
    params = planner_params(tmp_path / "params.yaml", tiny_checkpoint(tmp_path / "checkpoint"), frame_timeout_s=1.0)
    planner = start_planner(env, params, tmp_path / "planner.log")
    robot = Robot(domain, "camera")
    reports: list[dict] = []
    executed = robot.node.create_subscription(robot.String, EXECUTED, lambda msg: reports.append(json.loads(msg.data)),
                                              10)
    log = tmp_path / "robot_loop.log"
    loop = None
    try:
        with log.open("w") as out:
            loop = subprocess.Popen([sys.executable, str(EXAMPLE), "--ros-args", "-p", "max_steps:=3",
                                     "-p", "instruction:=put a washed apple in the fridge"],
                                    env=env, stdout=out, stderr=subprocess.STDOUT)
        # No frame before the loop's reports can reach this listener: step 0 waits for the first frame.
        robot.wait_until(lambda: executed.get_publisher_count() > 1, 60, "robot_loop discovered")  # Robot's own + it
        robot.spin(0.5)
        rgb = np.zeros((32, 32, 3), np.uint8)
        end = time.monotonic() + 60
        while loop.poll() is None and time.monotonic() < end:  # the camera: a frame every 0.1 s, stamped now
            robot.frame(time.time_ns(), rgb)
            robot.spin(0.1)
        robot.spin(0.5)
        assert loop.poll() == 0, log.read_text()
    finally:
        if loop is not None and loop.poll() is None:
            loop.kill()
        robot.close()
        assert stop_process(planner) == 0, (tmp_path / "planner.log").read_text()
    text = log.read_text()
    steps = [reply["step"] for reply in robot.replies]
    assert steps[:1] == [0] and steps == sorted(set(steps)) and len(steps) <= 3, steps
    assert f"done after {len(steps)} sub-goals" in text, text
    assert [report["step"] for report in reports] == steps[:-1]  # the last one (Stop or max_steps) ends the loop
    assert all(report["success"] is True and report["reason"] == "" for report in reports)
    assert "Traceback" not in text
