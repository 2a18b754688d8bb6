# Copyright 2025 hapfi_ros developers. MIT License.
"""The ``alfred_sim`` node: the planner's sub-goals executed in a simulated ALFRED world, closed loop.

Same topics and step protocol as ``alfred_player``: for each episode it publishes ``alfred/episode`` and
the instruction, then the rendered frame (``camera/image_raw``) and ``detections`` of the current state,
waits for the planner's ``hapfi/subgoal`` for that step (re-publishing the frame every 0.5 s), executes the
sub-goal in the simulated world (:class:`~hapfi_ros.alfred.executor.EpisodeRun`: ALFRED's preconditions,
injected failures drawn from (seed, episode) as ``hapfi rollout`` draws them) and reports it on
``hapfi/executed`` with its real outcome (``success`` false where a precondition failed, with the
``reason``; a silent injected failure reports true) and the ``step`` it completes, then sends the frame of
what follows. The episode ends at Stop or at the step limit; its outcome (task success from ALFRED's goal
conditions) is printed, and with ``--record OUT`` written with the plans and reports to a plan bag
(``alfred/outcome``; closed cleanly at the end, on Ctrl-C and on SIGTERM). At the end it prints the
rollout table (``hapfi rollout``'s, which runs the same loop offline).

    ros2 run hapfi_ros alfred_sim --episode bags/ --failure-rate 0.5 --seed 0 --record /tmp/closed_loop
"""

from __future__ import annotations

import argparse
import json
import sys
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

from rclpy.executors import SingleThreadedExecutor
from rclpy.utilities import remove_ros_args
from std_msgs.msg import String

from hapfi_ros.cameras import add_camera_arg, add_scene_style_arg
from hapfi_ros.errors import InvalidInput
from hapfi_ros.nodes.alfred_player import (
    AlfredPlayer,
    add_driver_args,
    check_driver_options,
    drive,
    resolve_episode_bags,
)
from hapfi_ros.ros_io import instruction_message, ns_to_stamp
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.topics import EPISODE, EXECUTED, OUTCOME, SUBGOAL

if TYPE_CHECKING:
    from hapfi_ros.alfred.executor import EpisodeRun, Observation

NODE_NAME = "alfred_sim"


class AlfredSim(AlfredPlayer):
    """The player's publishers, recording and step protocol; each step's sub-goal is executed, not replayed."""

    def __init__(self, record: Path | None, stop_signals: list[int], detections_format: str = "json") -> None:
        super().__init__(record, stop_signals, detections_format, NODE_NAME)

    def publish_seen(self, seen: Observation) -> None:
        """The frame and detections of an ``EpisodeRun.observation()``."""
        self.publish_frame(seen.stamp_ns, seen.image, seen.detections)

    def play(self, executor: SingleThreadedExecutor, run: EpisodeRun, timeout_s: float) -> None:
        """One episode closed loop: ``run`` is a fresh :class:`~hapfi_ros.alfred.executor.EpisodeRun`."""
        from hapfi_ros.alfred.synth import REPORT_LEAD_NS
        from hapfi_ros.evaluation.outcomes import describe_outcome

        episode_id = run.episode.episode_id
        metadata_text = json.dumps(run.metadata())
        self.record(EPISODE, metadata_text)
        self.wait_for_planner(executor, timeout_s)
        self.answers.clear()
        self.episode_pub.publish(String(data=metadata_text))
        self.instruction_pub.publish(String(data=instruction_message(run.episode.instruction,
                                                                     run.episode.step_instructions)))
        logger = self.get_logger()
        logger.info(f"{episode_id}: closed loop, at most {run.step_limit} steps: {run.episode.instruction!r:.100}")
        while not run.done:
            seen = run.observation()
            planned = self.wait_for_answer(executor, episode_id, seen.step, partial(self.publish_seen, seen),
                                           timeout_s, published=seen.step > 0)
            try:
                subgoal = SubGoal.from_dict(planned)
            except InvalidInput as error:
                raise InvalidInput(f"{episode_id} step {run.steps}: the planner's answer is no sub-goal: {error}") \
                    from None
            result = run.execute(subgoal)
            if not run.done:
                # The report of this step, then the frame of what follows at once (the planner works while
                # this step is recorded), stamped as the player's bags stamp them.
                after = run.observation()
                report = subgoal.to_dict(success=result["success"], episode=episode_id, step=result["step"],
                                         stamp=ns_to_stamp(after.stamp_ns - REPORT_LEAD_NS))
                if "reason" in result:
                    report["reason"] = result["reason"]
                self.executed_pub.publish(String(data=json.dumps(report)))
                self.publish_seen(after)
                self.record(EXECUTED, json.dumps(report))
            self.record(SUBGOAL, json.dumps(planned))
            # Debug, not info: a printing rclpy log call is slow (it reads the caller's source; benchmarks/README.md).
            logger.debug(f"step {result['step']}: {subgoal.words()}: "
                         f"{'done' if result['success'] else 'refused, ' + result['reason']}")
        outcome = run.outcome()
        self.record(OUTCOME, json.dumps(outcome))
        print(describe_outcome(outcome), flush=True)

    def report(self) -> None:
        """The rollout table of the episodes run, and where they were recorded."""
        from hapfi_ros.evaluation.outcomes import format_summary, summarize

        outcomes = self.pairer.outcomes
        if outcomes:
            print(format_summary("hapfi_planner", summarize(outcomes)))
        if self.record_path is not None:
            print(f"recorded {len(outcomes)} episodes ({sum(o['steps'] for o in outcomes)} steps) to "
                  f"{self.record_path}")


def episode_runs(options: argparse.Namespace) -> list[EpisodeRun]:
    """The :class:`~hapfi_ros.alfred.executor.EpisodeRun` of each episode asked for (which checks the
    failure rate, the step limit and the size)."""
    from hapfi_ros.alfred.bags import executable_episodes
    from hapfi_ros.alfred.executor import EpisodeRun
    from hapfi_ros.alfred.synth import Appearance, load_scene_objects
    from hapfi_ros.alfred.trajectories import load_episodes, spread_over_task_types

    if options.alfred_dir is None:
        episodes, scene_objects = executable_episodes(resolve_episode_bags(options.episode or ""))
    else:
        episodes, scene_objects = load_episodes(options.alfred_dir, options.split), {}
    episodes = spread_over_task_types(episodes, options.limit)
    if not episodes:
        raise InvalidInput(f"no episodes with a plan in split {options.split!r} of {options.alfred_dir}")
    if any(episode.floor_plan not in scene_objects for episode in episodes):
        scene_objects = {**load_scene_objects(options.scene_objects, options.alfred_dir), **scene_objects}
    appearance = Appearance(options.camera, options.scene_style)
    return [EpisodeRun(episode, options.seed, options.failure_rate, scene_objects, options.size, options.step_limit,
                       appearance, options.world) for episode in episodes]


def main(args: list[str] | None = None) -> int:
    argv = remove_ros_args(args if args is not None else sys.argv)[1:]
    parser = argparse.ArgumentParser(
        prog=NODE_NAME, description=__doc__.split("\n\n")[0],
        epilog="The same seed gives every planner the same rooms, frames and failures, here and in hapfi rollout. "
               "Each step is logged at debug level: add --ros-args --log-level alfred_sim:=debug")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--episode", help="an episode bag, a folder of bags (all, in order) or a shipped name "
                                          "(bags/<episode>, a bare <episode>, bags/): their ALFRED episodes, run "
                                          "closed loop (default: all the bundled bags)")
    source.add_argument("--alfred-dir", help="a json_2.1.0 folder (holding the split folders) or an ALFRED "
                                             ".tar.xz file: the episodes of --split")
    parser.add_argument("--split", default="valid_seen", help="split of --alfred-dir (default valid_seen)")
    parser.add_argument("--limit", type=int, help="only N episodes, spread over the seven task types")
    parser.add_argument("--failure-rate", type=float, default=0.0,
                        help="share of episodes with injected failures, as for hapfi synth (default 0)")
    parser.add_argument("--seed", type=int, default=0, help="world, frame and failure seed (default 0)")
    parser.add_argument("--step-limit", type=int,
                        help="sub-goals per episode before it counts as failed (default: twice the expert plan + 5)")
    parser.add_argument("--size", type=int, default=300, help="frame width and height in pixels (default 300)")
    parser.add_argument("--scene-objects", help="scene_objects.json for episodes whose bags do not carry their "
                                                "floor plan's objects (default: the one beside the ALFRED data)")
    parser.add_argument("--world", metavar="scene|plan",
                        help="scene: each episode's own ALFRED room; plan: hapfi synth's world inferred from the plan "
                             "(default: scene where the episode carries its scene)")
    add_scene_style_arg(parser)
    add_camera_arg(parser)
    add_driver_args(parser, "write plans, reports and outcomes to this new plan bag folder")
    options = parser.parse_args(argv)
    try:
        check_driver_options(options)
        runs = episode_runs(options)
    except (InvalidInput, FileNotFoundError, NotADirectoryError) as error:
        print(f"{NODE_NAME}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{NODE_NAME}: interrupted", file=sys.stderr)
        return 130
    return drive(NODE_NAME, args, lambda stop_signals: AlfredSim(options.record, stop_signals,
                                                                 options.detections_format), runs, options.timeout)


if __name__ == "__main__":
    sys.exit(main())
