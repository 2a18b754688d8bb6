"""Two robots on one ROS domain: planners and players in the namespaces /robot1 and /robot2.

Every topic but ``/diagnostics`` is relative, so ``-r __ns:=/robotN`` gives each robot its own set; the
shipped parameter key ``/**/hapfi_planner`` reaches both planners. Each player replays its own episode at
the same time as the other: every plan recorded must be its own episode's, every step answered once,
and ``/diagnostics`` tells the two planners apart by their full names.
"""

from __future__ import annotations

import json
import subprocess

from hapfi_ros.alfred.bags import read_episode_bag, write_episode_bag
from hapfi_ros.alfred.synth import render_episode
from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.evaluation.recording import read_plan_bags
from hapfi_ros.topics import DIAGNOSTICS, SUBGOAL

from .conftest import FIXTURE_ALFRED
from .ros_helpers import (
    DOMAINS,
    PLANNER,
    PLAYER,
    Robot,
    needs_entry_points,
    planner_params,
    read_bag,
    ros_env,
    start_planner,
    stop_process,
    tiny_checkpoint,
)

pytestmark = needs_entry_points(PLANNER, PLAYER)
ROBOTS = ("/robot1", "/robot2")


def test_two_planners_in_two_namespaces_plan_their_own_episodes(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray

    from hapfi_ros.nodes.qos import RELIABLE

    tiny_checkpoint(tmp_path / "checkpoint")
    episodes = load_episodes(FIXTURE_ALFRED, "train", "location")[:2]
    bags = [write_episode_bag(tmp_path / f"bag{index}", render_episode(episode, seed=0, size=32))
            for index, episode in enumerate(episodes)]
    env = ros_env(tmp_path, next(DOMAINS))
    params = planner_params(tmp_path / "params.yaml", tmp_path / "checkpoint", image_reliability="reliable")
    planners = [start_planner(env, params, tmp_path / f"planner{index}.log", "-r", f"__ns:={robot}")
                for index, robot in enumerate(ROBOTS)]
    robot = Robot(int(env["ROS_DOMAIN_ID"]), "observer")
    statuses: dict[str, dict[str, str]] = {}
    robot.node.create_subscription(DiagnosticArray, DIAGNOSTICS, lambda msg: statuses.update(
        {status.name: {value.key: value.value for value in status.values} for status in msg.status}), RELIABLE)
    try:
        players = [subprocess.Popen([str(PLAYER), "--episode", str(bag), "--record", str(tmp_path / f"plans{index}"),
                                     "--timeout", "30", "--ros-args", "-r", f"__ns:={robot_ns}"],
                                    env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                   for index, (bag, robot_ns) in enumerate(zip(bags, ROBOTS, strict=True))]
        for player in players:
            _, stderr = player.communicate(timeout=120)
            assert player.returncode == 0, stderr[-2000:]
        steps = [len(read_episode_bag(bag).steps) for bag in bags]
        names = [f"{robot_ns}/hapfi_planner: planning" for robot_ns in ROBOTS]
        robot.wait_until(lambda: all(int(statuses.get(name, {}).get("steps_planned", -1)) == count
                                     for name, count in zip(names, steps, strict=True)), 20, "both diagnostics")
    finally:
        robot.close()
        returncodes = [stop_process(planner) for planner in planners]
    assert returncodes == [0, 0]
    for index, (episode, count, name) in enumerate(zip(episodes, steps, names, strict=True)):
        plans = [json.loads(text) for topic, _, text in read_bag(tmp_path / f"plans{index}") if topic == SUBGOAL]
        assert [(plan["episode"], plan["step"]) for plan in plans] == [(episode.episode_id, step)
                                                                     for step in range(count)]
        pairer = read_plan_bags([tmp_path / f"plans{index}"])
        assert (pairer.duplicate_plans, pairer.unanswered_steps, pairer.unpaired_plans) == (0, 0, 0)
        assert statuses[name]["episode"] == episode.episode_id
        assert (statuses[name]["inputs_rejected"], statuses[name]["missed_reports"]) == ("0", "0")
    assert episodes[0].episode_id != episodes[1].episode_id
