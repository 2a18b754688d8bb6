"""The lifecycle planner over real Fast DDS, driven through its lifecycle and parameter services.

A planner process started with ``autostart: false`` (a tiny random checkpoint) is taken through
configure, activate, deactivate and cleanup by a :class:`~test.ros_helpers.Robot` that calls the
``/hapfi_planner/change_state`` service, as ``ros2 lifecycle set`` does (the ros2 command line itself
is tested in test_ros_cli.py where it is installed).
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from hapfi_ros.topics import INSTRUCTION

from .ros_helpers import (
    DOMAINS,
    NS_PER_S,
    PLANNER,
    Robot,
    needs_entry_points,
    planner_params,
    ros_env,
    stop_process,
    tiny_checkpoint,
    wait_for_text,
)

pytestmark = needs_entry_points(PLANNER)
NODE = "/hapfi_planner"
RGB = np.random.default_rng(3).integers(0, 256, (40, 40, 3), dtype=np.uint8)
PICKUP = {"action": "PickupObject", "object": "Apple", "receptacle": "empty"}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("checkpoint") / "tiny-full")


def call(robot: Robot, service_type, name: str, request, timeout: float = 30):
    """Call a service of the planner from the robot's node and wait for the answer."""
    client = robot.node.create_client(service_type, name)
    try:
        robot.wait_until(client.service_is_ready, timeout, f"{name} available")
        future = client.call_async(request)
        robot.wait_until(future.done, timeout, f"{name} answered")
        return future.result()
    finally:
        robot.node.destroy_client(client)


def state(robot: Robot) -> str:
    from lifecycle_msgs.srv import GetState

    return call(robot, GetState, f"{NODE}/get_state", GetState.Request()).current_state.label


def transition(robot: Robot, name: str) -> bool:
    """Whether the planner took the transition ``name`` (configure, activate, deactivate, cleanup)."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    request = ChangeState.Request()
    request.transition.id = getattr(Transition, f"TRANSITION_{name.upper()}")
    return call(robot, ChangeState, f"{NODE}/change_state", request).success


def set_parameter(robot: Robot, name: str, value):
    """The SetParametersResult of setting one parameter."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
    return call(robot, SetParameters, f"{NODE}/set_parameters", request).results[0]


def test_the_unconfigured_planner_has_not_imported_torch():
    code = "import sys, hapfi_ros.nodes.planner; print('torch' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.stdout.strip() == "False", result.stderr


def test_lifecycle_configure_activate_deactivate_cleanup(tmp_path, checkpoint):
    env = ros_env(tmp_path, next(DOMAINS))
    params = planner_params(tmp_path / "params.yaml", tmp_path / "no-such-checkpoint", autostart=False,
                            image_reliability="reliable", history_length=2)
    log = tmp_path / "planner.log"
    started = time.monotonic()
    with log.open("w") as out:
        process = subprocess.Popen([str(PLANNER), "--ros-args", "--params-file", str(params)], env=env,
                                   stdout=out, stderr=subprocess.STDOUT)
    robot = Robot(int(env["ROS_DOMAIN_ID"]))
    try:
        assert state(robot) == "unconfigured"
        up_s = time.monotonic() - started
        assert up_s < 15, up_s  # about 1 s here, idle; no model is loaded before configure
        # A bad checkpoint fails configure, with the reason in the log; the node stays unconfigured.
        assert not transition(robot, "configure") and state(robot) == "unconfigured"
        wait_for_text(log, "cannot load the checkpoint", 10, process)
        assert set_parameter(robot, "checkpoint", str(checkpoint)).successful  # unconfigured: allowed
        assert "one of executed, frame" in set_parameter(robot, "trigger", "sometimes").reason
        assert transition(robot, "configure") and state(robot) == "inactive"
        assert "l=2" in log.read_text() and robot.instruction_pub.get_subscription_count() == 0
        refused = set_parameter(robot, "checkpoint", "/elsewhere")
        assert not refused.successful and "read by configure and the planner is configured" in refused.reason
        assert set_parameter(robot, "image_reliability", "reliable").successful  # read by activate: not active yet
        assert transition(robot, "activate") and state(robot) == "active"
        assert "read by activate" in set_parameter(robot, "image_reliability", "best_effort").reason
        assert "read-only" in set_parameter(robot, "autostart", True).reason
        assert "out of range" in set_parameter(robot, "frame_timeout_s", 0.0).reason
        robot.wait_for_planner()
        robot.text(robot.instruction_pub, "Put a washed apple in the fridge.")
        robot.wait_until(lambda: robot.replies, 20, "step 0", resend=lambda: robot.frame(1 * NS_PER_S, RGB))
        # frame_timeout_s changes at run time: step 1 has no frame; it waits 100 s, then, set to 0.3 s, no longer.
        assert set_parameter(robot, "frame_timeout_s", 100.0).successful
        robot.report(PICKUP, int(1.5 * NS_PER_S))
        robot.spin(3)
        assert len(robot.replies) == 1
        assert set_parameter(robot, "frame_timeout_s", 0.3).successful
        robot.wait_until(lambda: len(robot.replies) == 2, 10, "step 1, stale")
        assert (robot.replies[1]["step"], robot.replies[1]["stale_frame"]) == (1, True)
        # Deactivated, the planner neither hears nor answers.
        assert transition(robot, "deactivate") and state(robot) == "inactive"
        robot.wait_until(lambda: robot.instruction_pub.get_subscription_count() == 0, 10, "subscriptions closed")
        robot.replies.clear()
        robot.frame(2 * NS_PER_S, RGB)
        robot.spin(0.5)
        assert robot.replies == []
        # Activated again, it hears the latched instruction again: a new episode, answered from step 0.
        assert transition(robot, "activate")
        robot.wait_until(lambda: robot.replies, 20, "step 0 again", resend=lambda: robot.frame(3 * NS_PER_S, RGB))
        assert robot.replies[0]["step"] == 0
        # Cleanup frees the model; configure loads it again.
        assert not transition(robot, "cleanup")  # only from inactive
        assert transition(robot, "deactivate") and transition(robot, "cleanup") and state(robot) == "unconfigured"
        assert transition(robot, "configure") and state(robot) == "inactive"
    finally:
        robot.close()
        returncode = stop_process(process)
    text = log.read_text()
    assert returncode == 0 and "Traceback" not in text, text
    assert text.count("waiting for an instruction on /" + INSTRUCTION) == 2


def test_a_bad_value_at_start_up_stops_the_planner_with_the_reason(tmp_path):
    env = ros_env(tmp_path, next(DOMAINS))
    for override, reason in (("trigger:=sometimes", "trigger must be one of executed, frame"),
                             ("score_threshold:=2.0", "out of range")):
        result = subprocess.run([str(PLANNER), "--ros-args", "-p", override], env=env, capture_output=True,
                                text=True, timeout=60)
        assert result.returncode == 2 and reason in result.stderr and "Traceback" not in result.stderr, result.stderr
