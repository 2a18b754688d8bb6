"""The package through the real ROS 2 command line and launch system, run as a user runs them.

Every command runs in a new bash that sources ``.ros-ws/setup.bash`` (``make ros-tools`` builds it from
``../shared/ros``; the venv is not activated there), most of them in a folder outside the checkout and with
shipped names only: ``ros2 pkg``, ``ros2 run hapfi_ros planner`` with the installed parameter file and
``checkpoint:=hapfi-full``, ``ros2 param get/set``, ``ros2 topic echo``, ``alfred_player`` and ``alfred_sim``
on bundled episodes by name, ``hapfi evaluate --bags bags``, ``ros2 launch hapfi_ros replay.launch.py``
replaying and recording a bundled bag that ``hapfi score`` then scores, ``planner.launch.py`` in a
namespace, ``closed_loop.launch.py`` with a planner that fails to start, and the ``ros2 lifecycle``
transitions of the planner (helpers in ``test/ros_shell.py``). Skipped with a reason without
``../shared/ros``.
"""

from __future__ import annotations

import json
import re
import time

import numpy as np
import pytest
import yaml

from .ros_helpers import DOMAINS, Robot, wait_for_text
from .ros_shell import (
    NODE_TIMEOUT_S,
    REPO,
    ROS_WS,
    installed_share,
    lifecycle_get,
    lifecycle_set,
    ros2_until,
    run_sourced,
    session_processes,
    shell_env,
    start_sourced,
    stop_group,
)

#: A short bundled episode (7 steps), given by name: the player finds it in the installed bags/.
EPISODE = "trial_T20190907_054906_608944_0"
#: How long the planner may take to load its model and become active on a loaded 2-core machine.
ACTIVE_TIMEOUT_S = 120


def test_setup_bash_gives_ros2_and_this_checkouts_package(ros_tools, tmp_path):
    env = shell_env(tmp_path, next(DOMAINS))
    executables = run_sourced(["ros2", "pkg", "executables", "hapfi_ros"], env)
    assert executables.returncode == 0, executables.stdout
    assert {"hapfi_ros planner", "hapfi_ros alfred_player", "hapfi_ros alfred_sim", "hapfi_ros hapfi"} <= set(
        executables.stdout.splitlines()), executables.stdout
    prefix = run_sourced(["ros2", "pkg", "prefix", "hapfi_ros"], env)
    assert prefix.stdout.strip() == str(ROS_WS / "install" / "hapfi_ros"), prefix.stdout
    # Outside the checkout, so that the source tree is not what Python finds first.
    where = run_sourced(["bash", "-c", "command -v ros2 && python -c 'import hapfi_ros; print(hapfi_ros.__file__)'"],
                        env, cwd=tmp_path)
    assert where.returncode == 0, where.stdout
    ros2, module = where.stdout.split()
    assert ros2 == str(REPO / ".venv" / "bin" / "ros2")
    assert module.startswith(str(ROS_WS / "install" / "hapfi_ros")), where.stdout


def test_setup_bash_gives_vision_msgs(ros_tools, tmp_path):
    env = shell_env(tmp_path, next(DOMAINS))
    show = run_sourced(["ros2", "interface", "show", "vision_msgs/msg/Detection2DArray"], env)
    assert show.returncode == 0 and "Detection2D[] detections" in show.stdout, show.stdout
    code = ("from vision_msgs.msg import Detection2D, Detection2DArray; "
            "array = Detection2DArray(detections=[Detection2D()]); "
            "array.detections[0].bbox.center.position.x = 12.5; print(array.detections[0].bbox.center.position.x)")
    imported = run_sourced(["python", "-c", code], env, cwd=tmp_path)
    assert imported.returncode == 0 and imported.stdout.split()[-1] == "12.5", imported.stdout


@pytest.fixture(scope="module")
def planner(ros_tools, tmp_path_factory):
    """``ros2 run hapfi_ros planner --ros-args --params-file $(ros2 pkg prefix --share
    hapfi_ros)/config/planner.yaml -p checkpoint:=hapfi-full``, as the docs say, run in a folder outside the
    checkout, on its own domain."""
    tmp_path = tmp_path_factory.mktemp("ros2_run")
    domain = next(DOMAINS)
    env = shell_env(tmp_path, domain)
    log = tmp_path / "planner.log"
    params_file = installed_share(env) / "config" / "planner.yaml"
    process = start_sourced(["ros2", "run", "hapfi_ros", "planner", "--ros-args", "--params-file", params_file,
                             "-p", "checkpoint:=hapfi-full"], env, log, cwd=tmp_path)
    try:
        wait_for_text(log, "waiting for an instruction", ACTIVE_TIMEOUT_S, process)
        yield {"env": env, "domain": domain, "log": log, "cwd": tmp_path}
    finally:
        returncode = stop_group(process)
    assert returncode == 0, log.read_text()
    assert "Traceback" not in log.read_text(), log.read_text()


def ros2_param(planner, *args: str) -> str:
    result = run_sourced(["ros2", "param", args[0], "--no-daemon", "--timeout", str(NODE_TIMEOUT_S),
                          "/hapfi_planner", *args[1:]], planner["env"])
    assert result.returncode == 0, result.stdout
    return result.stdout.strip()


def test_ros2_run_planner_with_the_params_file_and_a_checkpoint_name_from_anywhere(planner):
    assert lifecycle_get(planner["env"]) == "active"
    # The shipped model is found by name through the ament index of the workspace.
    assert str(ROS_WS / "install" / "hapfi_ros" / "share" / "hapfi_ros" / "models" / "hapfi-full") in \
        planner["log"].read_text()
    assert ros2_param(planner, "get", "history_length") == "Integer value is: 0"  # as config/planner.yaml says
    assert ros2_param(planner, "get", "trigger") == "String value is: executed"


def test_ros2_param_set_a_runtime_parameter(planner):
    assert ros2_param(planner, "set", "score_threshold", "0.25") == "Set parameter successful"
    try:
        assert ros2_param(planner, "get", "score_threshold") == "Double value is: 0.25"
    finally:
        assert ros2_param(planner, "set", "score_threshold", "0.0") == "Set parameter successful"


def test_ros2_topic_echo_shows_the_planned_subgoal(planner, tmp_path):
    log = tmp_path / "echo.log"
    echo = start_sourced(["ros2", "topic", "echo", "--no-daemon", "--spin-time", "5", "--full-length",
                          "hapfi/subgoal", "--once"], planner["env"], log)
    robot = Robot(planner["domain"])
    try:
        robot.wait_for_planner(60)
        # The robot's own subscription and the echo's.
        robot.wait_until(lambda: robot.node.count_subscribers("/hapfi/subgoal") >= 2 or echo.poll() is not None,
                         60, "ros2 topic echo subscribed")
        assert echo.poll() is None, log.read_text()
        robot.text(robot.instruction_pub, "Put a washed apple in the fridge.")
        rgb = np.zeros((300, 300, 3), dtype=np.uint8)
        robot.wait_until(lambda: robot.replies, 60, "sub-goal 0", resend=lambda: robot.frame(1_000_000_000, rgb))
        echo.wait(timeout=30)
    finally:
        robot.close()
        stop_group(echo)
    assert echo.returncode == 0, log.read_text()
    message = yaml.safe_load(log.read_text().split("\n---")[0])
    echoed = json.loads(message["data"])
    assert echoed == robot.replies[0]
    assert echoed["step"] == 0 and {"action", "object", "receptacle", "scores"} <= set(echoed)


def test_alfred_player_and_alfred_sim_run_bundled_episodes_by_name_from_anywhere(planner):
    player = run_sourced(["ros2", "run", "hapfi_ros", "alfred_player", "--episode", EPISODE, "--timeout", "60"],
                         planner["env"], timeout=180, cwd=planner["cwd"])
    assert player.returncode == 0, player.stdout
    # Actions, Objects, Receptacles, Total, Plan exact and Recovery Total (the episode has a recovery step)
    assert len(table_row(player.stdout)) == 6 and "Traceback" not in player.stdout
    sim = run_sourced(["ros2", "run", "hapfi_ros", "alfred_sim", "--episode", "bags/", "--limit", "1",
                       "--timeout", "60"], planner["env"], timeout=180, cwd=planner["cwd"])
    assert sim.returncode == 0, sim.stdout
    # One episode run closed loop to its end (whatever its outcome), and the rollout table.
    assert len(re.findall(r"^trial_\S+: .*; goal conditions \d+/\d+", sim.stdout, re.MULTILINE)) == 1, sim.stdout
    assert re.search(r"^hapfi_planner \|", sim.stdout, re.MULTILINE) and "Traceback" not in sim.stdout, sim.stdout


def test_hapfi_evaluates_the_bundled_bags_by_name_from_anywhere(ros_tools, tmp_path):
    env = shell_env(tmp_path, next(DOMAINS))
    result = run_sourced(["hapfi", "evaluate", "--bags", "bags", "--limit", "1", "--json"], env, timeout=180,
                         cwd=tmp_path)
    assert result.returncode == 0, result.stdout
    summary = json.loads(result.stdout.splitlines()[-1])
    assert summary["episodes"] == 1 and summary["checkpoint"] == "hapfi-full", summary


def table_row(text: str, name: str = "hapfi_planner") -> list[float]:
    """The numbers of the score table's row ``name`` (Actions, Objects, Receptacles, Total, Plan exact)."""
    row = re.search(rf"^.*{name}\s*\|(.*)$", text, re.MULTILINE)
    assert row, text
    return [float(cell) for cell in row.group(1).split("|")]


def test_ros2_launch_replays_and_records_an_episode_that_hapfi_score_scores(ros_tools, tmp_path):
    env = shell_env(tmp_path, next(DOMAINS))
    plans, log = tmp_path / "plans", tmp_path / "launch.log"
    launch = start_sourced(["ros2", "launch", "hapfi_ros", "replay.launch.py", f"episode:={EPISODE}",
                            f"record:={plans}"], env, log, cwd=tmp_path)
    try:
        returncode = launch.wait(timeout=180)
    finally:
        stop_group(launch)
    output = log.read_text()
    assert returncode == 0, output
    assert "Traceback" not in output and "process has died" not in output, output
    metadata = yaml.safe_load((REPO / "bags" / EPISODE / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    steps = next(topic["message_count"] for topic in metadata["topics_with_message_count"]
                 if topic["topic_metadata"]["name"] == "alfred/expert_subgoal")
    assert f"recorded {steps} steps to {plans}" in output, output

    score = run_sourced(["hapfi", "score", plans, "--json"], env, cwd=tmp_path)
    assert score.returncode == 0, score.stdout
    summary = json.loads(score.stdout.splitlines()[-1])
    assert (summary["steps"], summary["episodes"], summary["unanswered_steps"], summary["unpaired_plans"]) == \
        (steps, 1, 0, 0), summary
    # The recording scores what the player measured live.
    live = table_row(output)
    assert live == [round(summary[key], 2)
                    for key in ("actions", "objects", "receptacles", "total", "plan_exact", "recovery_total")]
    assert table_row(score.stdout) == live


def test_planner_launch_starts_the_planner_in_its_namespace_with_its_remaps(ros_tools, tmp_path):
    """``planner.launch.py namespace:=robot1 managed:=true``: launch configures and activates the planner, which
    reads its camera from the remapped topic in the namespace; Ctrl-C ends the launch with 0."""
    env = shell_env(tmp_path, next(DOMAINS))
    log = tmp_path / "launch.log"
    launch = start_sourced(["ros2", "launch", "hapfi_ros", "planner.launch.py", "namespace:=robot1",
                            "managed:=true", "checkpoint:=hapfi-full", "camera_topic:=front/image_raw"],
                           env, log, cwd=tmp_path)
    try:
        state = ros2_until(["lifecycle", "get", "--no-daemon", "--spin-time", "1", "/robot1/hapfi_planner"], env,
                           lambda r: r.stdout.startswith("active") or launch.poll() is not None, ACTIVE_TIMEOUT_S,
                           "/robot1/hapfi_planner active")
        assert state.stdout.startswith("active"), state.stdout + log.read_text()
        ros2_until(["node", "list", "--no-daemon", "--spin-time", "2"], env,
                   lambda r: "/robot1/hapfi_planner" in r.stdout.split(), what="/robot1/hapfi_planner in node list")
        info = ros2_until(["node", "info", "--no-daemon", "--spin-time", "2", "/robot1/hapfi_planner"], env,
                          lambda r: "Subscribers:" in r.stdout, what="node info")
        assert "/robot1/front/image_raw: sensor_msgs/msg/Image" in info.stdout, info.stdout
        assert "/robot1/instruction: std_msgs/msg/String" in info.stdout, info.stdout
    finally:
        returncode = stop_group(launch)
    output = log.read_text()
    assert returncode == 0, output
    assert "Traceback" not in output, output


@pytest.mark.parametrize("managed", ["false", "true"])
def test_a_closed_loop_launch_whose_planner_fails_exits_non_zero_and_leaves_no_process(ros_tools, tmp_path,
                                                                                        managed):
    """``checkpoint:=no-such-model``: the planner exits (or, managed, its configure transition fails); the launch
    shuts alfred_sim down and ``ros2 launch`` returns 1 within seconds, nothing left running."""
    env = shell_env(tmp_path, next(DOMAINS))
    log = tmp_path / "launch.log"
    started = time.monotonic()
    launch = start_sourced(["ros2", "launch", "hapfi_ros", "closed_loop.launch.py", "checkpoint:=no-such-model",
                            f"managed:={managed}"], env, log, cwd=tmp_path)
    try:
        returncode = launch.wait(timeout=90)
    finally:
        stop_group(launch)
    took_s = time.monotonic() - started
    output = log.read_text()
    assert returncode == 1, output
    assert took_s < 60, (took_s, output)  # 3 to 8 s here (loaded 2-core machine)
    assert "'no-such-model' is neither a path nor a shipped name under models/" in output, output
    assert "hapfi-full" in output and "shutting the launch down" in output, output
    assert "Traceback" not in output, output
    assert session_processes(launch.pid) == []


def test_ros2_lifecycle_drives_the_planner(ros_tools, tmp_path):
    """``autostart:=false``: the planner comes up unconfigured and ``ros2 lifecycle set`` walks it through
    configure (a bad checkpoint fails it), activate (it plans; a transition not out of active is refused),
    deactivate and cleanup. Each transition is taken only from the state before it, so a successful one
    also proves the state the previous one left."""
    domain = next(DOMAINS)
    env = shell_env(tmp_path, domain)
    log = tmp_path / "planner.log"
    params_file = installed_share(env) / "config" / "planner.yaml"
    process = start_sourced(["ros2", "run", "hapfi_ros", "planner", "--ros-args", "--params-file", params_file,
                             "-p", "autostart:=false", "-p", f"checkpoint:={tmp_path / 'no-such-model'}"], env, log,
                            cwd=tmp_path)

    def step(transition: str) -> None:
        result = lifecycle_set(env, transition)
        assert result.returncode == 0 and "Transitioning successful" in result.stdout, result.stdout + log.read_text()

    robot = None
    try:
        assert lifecycle_get(env) == "unconfigured"
        failed = lifecycle_set(env, "configure")
        assert "Transitioning successful" not in failed.stdout, failed.stdout
        assert "no-such-model" in log.read_text()
        reset = run_sourced(["ros2", "param", "set", "--no-daemon", "--timeout", str(NODE_TIMEOUT_S),
                             "/hapfi_planner", "checkpoint", ""], env)
        assert "Set parameter successful" in reset.stdout, reset.stdout
        step("configure")  # still unconfigured after the failed one
        step("activate")
        assert lifecycle_get(env) == "active"
        refused = lifecycle_set(env, "configure")
        assert refused.returncode != 0 and "Unknown transition requested" in refused.stdout, refused.stdout
        robot = Robot(domain)
        robot.wait_for_planner(60)
        robot.text(robot.instruction_pub, "Put a washed apple in the fridge.")
        rgb = np.zeros((300, 300, 3), dtype=np.uint8)
        robot.wait_until(lambda: robot.replies, 60, "sub-goal 0", resend=lambda: robot.frame(1_000_000_000, rgb))
        assert robot.replies[0]["step"] == 0
        step("deactivate")
        step("cleanup")
        assert lifecycle_get(env) == "unconfigured"
    finally:
        if robot is not None:
            robot.close()
        returncode = stop_group(process)
    assert returncode == 0, log.read_text()
    assert "Traceback" not in log.read_text(), log.read_text()
