# Copyright 2025 hapfi_ros developers. MIT License.
"""The ``alfred_player`` node: plays ALFRED episode bags as if it were the robot, records the plans.

For each episode it publishes ``alfred/episode`` and the instruction, then for each step the frame
(``camera/image_raw``) and its ``detections`` with the bag's stamps, waits for the planner's
``hapfi/subgoal`` for that step (re-publishing the same frame every 0.5 s), and reports the expert's
sub-goal on ``hapfi/executed`` (teacher forcing), each report naming the step it completes. Detections go
out as the bag has them (JSON) or, with ``--detections-format vision_msgs``, as ``vision_msgs/Detection2DArray``
(for a planner with ``detections_format:=vision_msgs``). With ``--record OUT`` it writes a plan bag
(:mod:`hapfi_ros.evaluation.recording`), closed cleanly at the end, on Ctrl-C and on SIGTERM. At the end it
prints the score table.

    ros2 run hapfi_ros alfred_player --episode bags/ --record /tmp/plans
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import Image
from std_msgs.msg import String

from hapfi_ros.errors import InvalidInput
from hapfi_ros.evaluation.metrics import format_table
from hapfi_ros.evaluation.recording import PlanPairer
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.nodes.messages import DETECTIONS_FORMATS, detection2d_array, image_message, import_vision_msgs
from hapfi_ros.nodes.qos import CAMERA_PUBLISHER, EVERY_MESSAGE, LATCHED, RELIABLE
from hapfi_ros.ros_io import instruction_message, ns_to_stamp
from hapfi_ros.topics import CAMERA, DETECTIONS, EPISODE, EXECUTED, EXPERT_SUBGOAL, INSTRUCTION, SUBGOAL

NODE_NAME = "alfred_player"
REPUBLISH_PERIOD_S = 0.5
SPIN_PERIOD_S = 0.02


class PlayerError(Exception):
    """The replay cannot go on (no planner, no answer in time); the message says what to do."""


class Stopped(Exception):
    """SIGINT or SIGTERM arrived; raised at the next safe point (never in the middle of a bag write)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def resolve_episode_bags(spec: str) -> list[Path]:
    """An episode bag folder, a folder of bags (all, in order), or a shipped name (``bags/<episode>``, a bare
    ``<episode>``, ``bags/`` for all)."""
    from hapfi_ros.alfred.bags import find_episode_bags
    from hapfi_ros.paths import find_shipped_path

    path = find_shipped_path("bags", spec)
    bags = find_episode_bags(path)
    if not bags:
        raise InvalidInput(f"no episode bags (folders with metadata.yaml) in {path}")
    return bags


class AlfredPlayer(Node):
    """Publishes what a robot would and listens for the planner's answers."""

    def __init__(self, record: Path | None, stop_signals: list[int], detections_format: str = "json",
                 node_name: str = NODE_NAME) -> None:
        super().__init__(node_name)
        self.episode_pub = self.create_publisher(String, EPISODE, LATCHED)
        self.instruction_pub = self.create_publisher(String, INSTRUCTION, LATCHED)
        self.image_pub = self.create_publisher(Image, CAMERA, CAMERA_PUBLISHER)
        self.vision_msgs = detections_format == "vision_msgs"
        detections_type = import_vision_msgs().Detection2DArray if self.vision_msgs else String
        self.detections_pub = self.create_publisher(detections_type, DETECTIONS, RELIABLE)
        self.executed_pub = self.create_publisher(String, EXECUTED, EVERY_MESSAGE)
        self.subgoal_sub = self.create_subscription(String, SUBGOAL, self.on_subgoal, EVERY_MESSAGE)
        self.answers: list[str] = []
        #: Signals received (appended by the handlers main installs); checked at every spin.
        self.stop_signals = stop_signals
        self.pairer = PlanPairer()
        self.record_path = record
        self.writer = None
        if record is not None:
            from hapfi_ros.alfred.bags import BagWriter

            self.writer = BagWriter(record)

    def on_subgoal(self, msg: String) -> None:
        self.answers.append(msg.data)

    def record(self, topic: str, text: str) -> None:
        self.pairer.add(topic, text)
        if self.writer is not None:
            self.writer.write_string(topic, text, time.time_ns())

    def close_recording(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def spin_once(self, executor: SingleThreadedExecutor) -> None:
        if self.stop_signals:
            raise Stopped(self.stop_signals[0])
        executor.spin_once(timeout_sec=SPIN_PERIOD_S)

    def wait_for_planner(self, executor: SingleThreadedExecutor, timeout_s: float) -> None:
        """Wait until a planner is matched on every topic: it subscribes to each one this node publishes and
        publishes the sub-goals it subscribes to (a message sent before its reader is matched is lost, e.g.
        the first executed report of a replay while discovery is still under way)."""
        end = time.monotonic() + timeout_s
        while unmatched := self.unmatched_topics():
            if time.monotonic() > end:
                raise PlayerError(
                    f"no planner on {', '.join(unmatched)} after {timeout_s:g} s: start it with "
                    "`ros2 run hapfi_ros planner` on the same ROS_DOMAIN_ID (and the same topic remaps)")
            self.spin_once(executor)

    def unmatched_topics(self) -> list[str]:
        """The topics on which no planner endpoint is matched with this node's yet."""
        publishers = (self.episode_pub, self.instruction_pub, self.image_pub, self.detections_pub, self.executed_pub)
        unmatched = [publisher.topic_name for publisher in publishers if not publisher.get_subscription_count()]
        return unmatched + ([] if self.subgoal_sub.get_publisher_count() else [self.subgoal_sub.topic_name])

    def publish_frame(self, stamp_ns: int, rgb: np.ndarray, detections: dict[str, Any]) -> None:
        self.image_pub.publish(image_message(rgb, stamp_ns, frame_id=detections.get("frame_id", "camera")))
        self.detections_pub.publish(detection2d_array(detections, stamp_ns) if self.vision_msgs
                                    else String(data=json.dumps({**detections, "stamp": ns_to_stamp(stamp_ns)})))

    def wait_for_answer(self, executor: SingleThreadedExecutor, episode_id: str, step: int, publish,
                        timeout_s: float, published: bool = False) -> dict[str, Any]:
        """Publish the frame (unless just ``published``; again every 0.5 s) until the planner answers this
        step; the answer (with the episode id)."""
        end = time.monotonic() + timeout_s
        next_publish = time.monotonic() + REPUBLISH_PERIOD_S if published else 0.0
        while True:
            for text in self.answers:
                try:
                    data = read_json_object(text, "the planner's answer")
                except InvalidInput:
                    continue
                answered = data.get("step") == step
                if answered and data.get("episode", episode_id) == episode_id:
                    self.answers.clear()
                    # A planner that has not heard alfred/episode answers without the id: pair it by ours.
                    return {"episode": episode_id, **data}
            self.answers.clear()
            now = time.monotonic()
            if now > end:
                raise PlayerError(f"no answer from the planner for {episode_id} step {step} within {timeout_s:g} s "
                                  "(is it still running? see its log)")
            if now >= next_publish:
                publish()
                next_publish = now + REPUBLISH_PERIOD_S
            self.spin_once(executor)

    def play(self, executor: SingleThreadedExecutor, bag: Path, timeout_s: float) -> None:
        from hapfi_ros.alfred.bags import read_episode_bag
        from hapfi_ros.alfred.synth import executed_reports, expert_message

        episode = read_episode_bag(bag)
        reports = executed_reports(episode)
        episode_id = episode.metadata["episode"]
        metadata_text = json.dumps(episode.metadata)
        self.record(EPISODE, metadata_text)
        self.wait_for_planner(executor, timeout_s)
        self.answers.clear()
        self.episode_pub.publish(String(data=metadata_text))
        self.instruction_pub.publish(String(data=instruction_message(
            episode.instruction, episode.metadata.get("step_instructions", ()))))
        logger = self.get_logger()
        logger.info(f"{episode_id}: {len(episode.steps)} steps: {episode.instruction!r:.100}")
        steps = episode.steps
        matched = 0
        publishers = [lambda step=step: self.publish_frame(step.stamp_ns, step.image, step.detections)
                      for step in steps]
        for index, step in enumerate(steps):
            planned = self.wait_for_answer(executor, episode_id, step.step, publishers[index], timeout_s,
                                           published=index > 0)
            if index < len(reports):
                # Teacher forcing: report the expert's sub-goal as done, as the episode bag does, and send the
                # next frame at once, so that the planner works while this step is recorded.
                self.executed_pub.publish(String(data=json.dumps(reports[index][1])))
                publishers[index + 1]()
            self.record(SUBGOAL, json.dumps(planned))
            self.record(EXPERT_SUBGOAL, json.dumps(expert_message(episode, step)))
            matched += planned.get("action") == step.expert.action
            # Debug, not info: a printing rclpy log call is slow (it reads the caller's source; benchmarks/README.md).
            logger.debug(
                f"step {step.step}: planned {planned.get('action')} {planned.get('object')} "
                f"{planned.get('receptacle')}; expert {step.expert.words()}{' (recovery)' if step.recovery else ''}")
        logger.info(f"{episode_id}: done, planned action = expert action at {matched} of {len(steps)} steps")

    def report(self) -> None:
        """The score table of the steps played, and where they were recorded."""
        records = self.pairer.records()
        if records:
            print(format_table([("hapfi_planner", self.pairer.scorer().summary("replay"))]))
        if self.record_path is not None:
            print(f"recorded {len(records)} steps to {self.record_path}")


def drive(name: str, args: list[str] | None, make_node: Callable[[list[int]], AlfredPlayer], items: Iterable[Any],
          timeout_s: float) -> int:
    """ROS up, ``node.play(executor, item, timeout_s)`` for each item, ROS down; the exit status.

    ``make_node(stop_signals)`` builds the node; SIGINT and SIGTERM are appended to ``stop_signals`` and
    stop it at its next spin. Whatever happens, its recording is closed (a valid bag) and its ``report()``
    printed. Status: 0, 2 on an error (said on standard error), 130 on Ctrl-C, 128 + the signal's number.
    """
    stop_signals: list[int] = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda received, frame: stop_signals.append(received))
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    status = 0
    try:
        node = make_node(stop_signals)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        for item in items:
            node.play(executor, item, timeout_s)
    except (PlayerError, InvalidInput, FileNotFoundError) as error:
        print(f"{name}: error: {error}", file=sys.stderr)
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        print(f"{name}: interrupted", file=sys.stderr)
        status = 130
    except Stopped as stop:
        print(f"{name}: stopped by {stop}", file=sys.stderr)
        status = 128 + stop.signum
    finally:
        if node is not None:
            node.close_recording()
            node.report()
            node.destroy_node()
        rclpy.try_shutdown()
    return status


def add_driver_args(parser: argparse.ArgumentParser, record_help: str) -> None:
    """``--timeout``, ``--record`` and ``--detections-format``, as the player and ``alfred_sim`` take them."""
    parser.add_argument("--timeout", type=float, default=10.0,
                        help="seconds to wait for the planner and for each answer (default 10)")
    parser.add_argument("--record", type=Path, help=record_help)
    parser.add_argument("--detections-format", choices=DETECTIONS_FORMATS, default="json",
                        help="publish detections as JSON strings (default) or vision_msgs/Detection2DArray")


def check_driver_options(options: argparse.Namespace) -> None:
    """InvalidInput where ``add_driver_args``' options cannot work: vision_msgs missing, ``--record`` there."""
    if options.detections_format == "vision_msgs":
        import_vision_msgs()
    if options.record is not None and options.record.exists():
        raise InvalidInput(f"{options.record} exists; --record needs a new folder")


def main(args: list[str] | None = None) -> int:
    argv = remove_ros_args(args if args is not None else sys.argv)[1:]
    parser = argparse.ArgumentParser(prog=NODE_NAME, description=__doc__.split("\n\n")[0],
                                     epilog="Each step's plan and truth are logged at debug level: add "
                                            "--ros-args --log-level alfred_player:=debug")
    parser.add_argument("--episode", default="",
                        help="an episode bag, a folder of bags (all, in order) or a shipped name: bags/<episode>, "
                             "a bare <episode>, bags/ (default: all the bundled bags)")
    add_driver_args(parser, "write the plans to this new plan bag folder")
    options = parser.parse_args(argv)
    try:
        check_driver_options(options)
        bags = resolve_episode_bags(options.episode)
    except (InvalidInput, FileNotFoundError, NotADirectoryError) as error:
        print(f"{NODE_NAME}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{NODE_NAME}: interrupted", file=sys.stderr)
        return 130
    return drive(NODE_NAME, args, lambda stop_signals: AlfredPlayer(options.record, stop_signals,
                                                                    options.detections_format), bags, options.timeout)


if __name__ == "__main__":
    sys.exit(main())
