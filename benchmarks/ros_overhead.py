"""Issue 6 item 3: ROS overhead, publish of a frame to the sub-goal's arrival minus the model's own time.

The planner runs as its own process (the ``planner`` entry point, a random-weight ``small`` full-row
checkpoint) over real Fast DDS on a private domain. This process plays the robot: for every step it
publishes the ``hapfi/executed`` report of the previous step, then the bundled bags' 300x300 rgb8 frame
and its detections, and times from just before the frame's publish to the sub-goal's arrival.

The model's own time is the ``inference_ms`` the planner reports with each sub-goal (HAPFI's step on that
very frame, in the planner process): overhead = round trip - inference_ms, step by step. Round trip minus
the planner's ``latency_ms`` (the answering callback to its publish) is the transport alone. For
comparison, the same steps also run beforehand in this process with ``StreamingPlanner`` ("model alone
here"): in another process the same step can take a few ms more or less, which ``round trip - model alone
here`` mixes into the overhead.
Step 0 of each episode (which follows the instruction's reset) and the whole first episode (warm-up) are
left out.

    .venv/bin/python benchmarks/ros_overhead.py [--quick]
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import (
    bundled_episodes,
    describe_machine,
    machine,
    percentiles_ms,
    planner_process,
    random_checkpoint,
    results_path,
    ros_environment,
    save_result,
    standard_arguments,
)

from hapfi_ros.alfred.synth import SyntheticEpisode, executed_reports
from hapfi_ros.model.checkpoint import load_checkpoint
from hapfi_ros.streaming import StreamingPlanner

HISTORY_LENGTH = 4
SCORE_THRESHOLD = 0.0  # the planner's default (config/planner.yaml)
REPUBLISH_S = 0.5
ANSWER_TIMEOUT_S = 30.0
#: Per-step figures, in print order (overhead = round trip - the planner's inference_ms).
FIGURES = ("round_trip", "inference", "planner_reported_latency", "overhead", "transport_only",
           "model_alone_here", "round_trip_minus_model_alone_here")


def model_alone_ms(checkpoint: Path, episodes: list[SyntheticEpisode]) -> list[list[float]]:
    """Per-step time (ms) of StreamingPlanner on the same steps, episode by episode, in this process."""
    model, tokenizer, _ = load_checkpoint(checkpoint)
    planner = StreamingPlanner(model, tokenizer, HISTORY_LENGTH, score_threshold=SCORE_THRESHOLD)
    times = []
    for episode in episodes:
        planner.reset(episode.instruction)
        episode_times = []
        for step in episode.steps:
            started = time.perf_counter()
            planner.step(step.image, step.detections["detections"], step.detections["width"],
                         step.detections["height"])
            episode_times.append((time.perf_counter() - started) * 1e3)
            planner.executed(step.expert)
        times.append(episode_times)
    return times


class Robot:
    """An rclpy node publishing what a robot would (the player's QoS) and timing each answer."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import Image
        from std_msgs.msg import String

        from hapfi_ros.nodes.qos import CAMERA_PUBLISHER, EVERY_MESSAGE, LATCHED, RELIABLE

        self.Image, self.String = Image, String
        self.node = rclpy.create_node("hapfi_benchmark_robot")
        self.instruction_pub = self.node.create_publisher(String, "instruction", LATCHED)
        self.image_pub = self.node.create_publisher(Image, "camera/image_raw", CAMERA_PUBLISHER)
        self.detections_pub = self.node.create_publisher(String, "detections", RELIABLE)
        self.executed_pub = self.node.create_publisher(String, "hapfi/executed", EVERY_MESSAGE)
        self.answers: list[tuple[int, str]] = []
        self.node.create_subscription(String, "hapfi/subgoal",
                                      lambda msg: self.answers.append((time.perf_counter_ns(), msg.data)),
                                      EVERY_MESSAGE)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)

    def wait_for_planner(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not (self.instruction_pub.get_subscription_count() and self.image_pub.get_subscription_count()
                   and self.node.count_publishers("/hapfi/subgoal")):
            if time.monotonic() > deadline:
                raise RuntimeError("the planner was not discovered")
            self.executor.spin_once(timeout_sec=0.02)

    def publish_frame(self, step) -> None:
        rgb = step.image
        image = self.Image(height=rgb.shape[0], width=rgb.shape[1], encoding="rgb8", step=rgb.shape[1] * 3,
                           data=np.ascontiguousarray(rgb).tobytes())
        image.header.stamp.sec, image.header.stamp.nanosec = divmod(step.stamp_ns, 1_000_000_000)
        image.header.frame_id = step.detections.get("frame_id", "camera")
        self.image_pub.publish(image)
        self.detections_pub.publish(self.String(data=json.dumps(step.detections)))

    def answer(self, step, number: int) -> tuple[float, dict, bool]:
        """Publish the frame and wait for the sub-goal of step ``number``: (ms, the reply, republished)."""
        self.answers.clear()
        started = time.perf_counter_ns()
        self.publish_frame(step)
        next_publish, republished = time.monotonic() + REPUBLISH_S, False
        deadline = time.monotonic() + ANSWER_TIMEOUT_S
        while True:
            for arrived, text in self.answers:
                reply = json.loads(text)
                if reply.get("step") == number:
                    return (arrived - started) / 1e6, reply, republished
            self.answers.clear()
            if time.monotonic() > deadline:
                raise RuntimeError(f"no answer for step {number} in {ANSWER_TIMEOUT_S} s")
            if time.monotonic() > next_publish:  # the frame was lost or came before the reset: send it again
                self.publish_frame(step)
                next_publish, republished = time.monotonic() + REPUBLISH_S, True
            self.executor.spin_once(timeout_sec=0.01)

    def play(self, episode: SyntheticEpisode) -> list[tuple[float, dict, bool]]:
        reports = executed_reports(episode)
        self.instruction_pub.publish(self.String(data=episode.instruction))
        timings = []
        for index, step in enumerate(episode.steps):
            if index:
                self.executed_pub.publish(self.String(data=json.dumps(reports[index - 1][1])))
            timings.append(self.answer(step, step.step))
        return timings

    def close(self) -> None:
        self.node.destroy_node()


def run(quick: bool = False, out: Path | None = None) -> dict:
    out = results_path(quick, out)
    info = machine()
    print(f"ros overhead (frame publish -> sub-goal, minus model time), {describe_machine(info)}", flush=True)
    episodes = bundled_episodes()
    episodes = episodes[:3] if quick else episodes + episodes  # about 210 timed steps in a full run
    with tempfile.TemporaryDirectory(prefix="hapfi-bench-ros-") as folder:
        folder = Path(folder)
        checkpoint = random_checkpoint(folder / "checkpoint", "small", "full")
        alone = model_alone_ms(checkpoint, episodes)
        env = ros_environment(folder / "ros_log")
        os.environ.update({key: env[key] for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR")})
        import rclpy

        rclpy.init()
        robot = Robot()
        try:
            with planner_process(checkpoint, env, folder / "planner.log", "-p", f"history_length:={HISTORY_LENGTH}",
                                 "-p", "image_reliability:=reliable"):
                robot.wait_for_planner()
                played = [robot.play(episode) for episode in episodes]
            echo = subprocess.Popen([sys.executable, __file__, "--echo-server"], env=env)
            try:
                robot.wait_for_planner()
                echoed = [robot.play(episode) for episode in episodes]
            finally:
                echo.send_signal(signal.SIGINT)
                echo.wait(timeout=15)
        finally:
            robot.close()
            rclpy.try_shutdown()
    floor = [total_ms / 1e3 for timings in echoed[1:] for total_ms, _, again in timings[1:] if not again]
    figures: dict[str, list[float]] = {key: [] for key in FIGURES}
    republished = 0
    for episode_timings, episode_alone in list(zip(played, alone, strict=True))[1:]:  # the first is a warm-up
        for (total_ms, reply, again), alone_ms in list(zip(episode_timings, episode_alone, strict=True))[1:]:
            if again:
                republished += 1
                continue
            for key, value_ms in (("round_trip", total_ms), ("inference", reply["inference_ms"]),
                                  ("planner_reported_latency", reply["latency_ms"]),
                                  ("overhead", total_ms - reply["inference_ms"]),
                                  ("transport_only", total_ms - reply["latency_ms"]),
                                  ("model_alone_here", alone_ms), ("round_trip_minus_model_alone_here",
                                                                   total_ms - alone_ms)):
                figures[key].append(value_ms / 1e3)
    result = {"machine": info, "quick": quick, "checkpoint": "random small full row", "history_length": HISTORY_LENGTH,
              "image": "300x300 rgb8 + detections JSON, after an executed report", "steps": len(figures["overhead"]),
              "steps_left_out_republished": republished,
              **{key: percentiles_ms(values) for key, values in figures.items()},
              "echo_round_trip": percentiles_ms(floor)}
    result["goal_p50_le_3ms"] = result["overhead"]["p50_ms"] <= 3.0
    result["goal_p99_le_10ms"] = result["overhead"]["p99_ms"] <= 10.0
    for key in FIGURES:
        print(f"  {key:34s}: p50 {result[key]['p50_ms']:8.2f} ms, p99 {result[key]['p99_ms']:8.2f} ms "
              f"({result[key]['n']} steps)")
    print(f"  {'echo_round_trip (transport floor)':34s}: p50 {result['echo_round_trip']['p50_ms']:8.2f} ms, p99 "
          f"{result['echo_round_trip']['p99_ms']:8.2f} ms ({result['echo_round_trip']['n']} steps)")
    print(f"  goals: overhead p50 <= 3 ms {result['goal_p50_le_3ms']}, p99 <= 10 ms {result['goal_p99_le_10ms']}")
    save_result("ros_overhead", result, out)
    return result


def echo_server() -> None:
    """A planner without a model, on the planner's topics and QoS: each step is answered (step number only) as
    soon as its frame and detections are in. Its round trip is the floor rclpy and Fast DDS set here."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from hapfi_ros.nodes.qos import EVERY_MESSAGE, LATCHED, RELIABLE, camera_subscription
    from hapfi_ros.ros_io import parse_detections, stamp_to_ns

    rclpy.init()
    node = rclpy.create_node("hapfi_benchmark_echo")
    state = {"step": -1, "answered": True, "image": None, "detections": None}
    reply = node.create_publisher(String, "hapfi/subgoal", EVERY_MESSAGE)

    def answer_when_paired() -> None:
        if not state["answered"] and state["image"] is not None and state["image"] == state["detections"]:
            reply.publish(String(data=json.dumps({"step": state["step"], "latency_ms": 0.0, "inference_ms": 0.0})))
            state["answered"] = True

    def open_step(step: int) -> None:
        state.update(step=step, answered=False, image=None, detections=None)

    def on_image(msg: Image) -> None:
        state["image"] = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
        answer_when_paired()

    def on_detections(msg: String) -> None:
        state["detections"] = parse_detections(msg.data).stamp_ns
        answer_when_paired()

    node.create_subscription(String, "instruction", lambda msg: open_step(0), LATCHED)
    node.create_subscription(String, "hapfi/executed", lambda msg: open_step(state["step"] + 1), EVERY_MESSAGE)
    node.create_subscription(Image, "camera/image_raw", on_image, camera_subscription(ReliabilityPolicy.RELIABLE))
    node.create_subscription(String, "detections", on_detections, RELIABLE)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    parser = standard_arguments(__doc__.split("\n\n")[0])
    parser.add_argument("--echo-server", action="store_true", help="run the model-free echo node (internal)")
    arguments = parser.parse_args()
    if arguments.echo_server:
        echo_server()
    else:
        run(arguments.quick, arguments.out)
