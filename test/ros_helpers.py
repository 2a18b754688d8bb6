"""Helpers for tests (and benchmarks/soak.py) that run the nodes as processes over real Fast DDS.

Every process gets its own ROS_DOMAIN_ID (from one counter per test run), discovery limited to
localhost and ROS logs under a temporary folder. :class:`Robot` is an in-process rclpy node in its own
context that plays the robot's side of the step protocol (docs/design.md §2: instruction, frames,
executed reports) and listens to ``hapfi/subgoal`` and ``/diagnostics``.
"""

from __future__ import annotations

import itertools
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hapfi_ros.nodes.messages import image_message, set_stamp
from hapfi_ros.ros_io import ns_to_stamp
from hapfi_ros.topics import CAMERA, DETECTIONS, DIAGNOSTICS, EPISODE, EXECUTED, INSTRUCTION, SUBGOAL

BIN = Path(sys.executable).parent
PLANNER, PLAYER, HAPFI = BIN / "planner", BIN / "alfred_player", BIN / "hapfi"
REMAPS = ["-r", f"{INSTRUCTION}:=task/instruction", "-r", f"{CAMERA}:=rgb/image",
          "-r", f"{DETECTIONS}:=rgb/detections"]
#: The player logs each step at debug level; tests that wait for "step 1: planned" turn it on.
STEP_LOGS = ["--log-level", "alfred_player:=debug"]
#: Thirty domains per test run (it uses about 25), spread by pid so that runs of several engineers at once
#: do not meet.
DOMAINS = itertools.count(20 + os.getpid() % 6 * 30)
NS_PER_S = 1_000_000_000


def needs_entry_points(*scripts: Path):
    """Skip a test module whose node entry points are not installed (the set-up installs them)."""
    import pytest

    return pytest.mark.skipif(not all(script.exists() for script in scripts),
                              reason="entry points missing: run .venv/bin/pip install --no-deps "
                                     "--no-build-isolation -e .")
#: vision_msgs as ``make ros-tools`` builds it into the workspace (it is not on PyPI).
WORKSPACE_VISION_MSGS = Path(__file__).resolve().parents[1] / ".ros-ws" / "install" / "vision_msgs"
_VISION_MSGS_SITE = (WORKSPACE_VISION_MSGS / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}"
                     / "site-packages")
#: Its libraries in the order they need each other.
_VISION_MSGS_LIBRARIES = ("generator_c", "typesupport_c", "typesupport_cpp", "typesupport_fastrtps_c",
                          "typesupport_fastrtps_cpp", "typesupport_introspection_c",
                          "typesupport_introspection_cpp", "generator_py")


def ros_env(tmp_path: Path, domain: int) -> dict[str, str]:
    """A node subprocess's environment: its own domain and log folder, faulthandler on, and the workspace's
    vision_msgs where ``make ros-tools`` built it."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_LOG_DIR=str(tmp_path / "ros_log"), RCUTILS_LOGGING_BUFFERED_STREAM="0", PYTHONUNBUFFERED="1",
               PYTHONFAULTHANDLER="1")  # a crash leaves its Python stack in the node's log
    if _VISION_MSGS_SITE.is_dir():
        for name, path in (("PYTHONPATH", _VISION_MSGS_SITE), ("LD_LIBRARY_PATH", WORKSPACE_VISION_MSGS / "lib")):
            env[name] = os.pathsep.join(filter(None, [str(path), env.get(name, "")]))
    return env


def import_vision_msgs() -> bool:
    """Whether vision_msgs imports in this process: installed (a ROS machine), or the workspace's, whose
    libraries are loaded first (the process started without them on LD_LIBRARY_PATH)."""
    try:
        import vision_msgs.msg  # noqa: F401
        return True
    except ImportError:
        if not _VISION_MSGS_SITE.is_dir():
            return False
    import ctypes

    for name in _VISION_MSGS_LIBRARIES:
        ctypes.CDLL(str(WORKSPACE_VISION_MSGS / "lib" / f"libvision_msgs__rosidl_{name}.so"), mode=ctypes.RTLD_GLOBAL)
    sys.path.insert(0, str(_VISION_MSGS_SITE))
    import vision_msgs.msg  # noqa: F401
    return True


def read_bag(folder: Path) -> list[tuple[str, int, str]]:
    """(topic, time, JSON text) of every message, read by rosbags' AnyReader."""
    from rosbags.highlevel import AnyReader

    with AnyReader([folder]) as reader:
        return [(connection.topic, stamp, reader.deserialize(raw, connection.msgtype).data)
                for connection, stamp, raw in reader.messages()]


def run_player(env: dict[str, str], *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([str(PLAYER), *args], env=env, capture_output=True, text=True, timeout=timeout)


def wait_for_text(path: Path, text: str, timeout: float, process: subprocess.Popen | None = None) -> None:
    end = time.monotonic() + timeout
    while text not in path.read_text():
        if process is not None and process.poll() is not None:
            raise AssertionError(f"process exited with {process.returncode}:\n{path.read_text()}")
        if time.monotonic() > end:
            raise AssertionError(f"{text!r} not seen within {timeout} s:\n{path.read_text()}")
        time.sleep(0.01)


def planner_params(path: Path, checkpoint: Path, **parameters: Any) -> Path:
    """A planner parameter YAML file with ``checkpoint`` and the given parameters."""
    values = {"checkpoint": str(checkpoint), **parameters}
    lines = [f"    {name}: {json.dumps(value)}" for name, value in values.items()]
    path.write_text("/**/hapfi_planner:\n  ros__parameters:\n" + "\n".join(lines) + "\n")
    return path


def tiny_checkpoint(folder: Path) -> Path:
    """A tiny random full-row checkpoint in ``folder``: what the planner processes of most tests load."""
    from hapfi_ros.model.checkpoint import save_checkpoint

    from .test_model import tiny_model, tiny_tokenizer

    tokenizer = tiny_tokenizer()
    save_checkpoint(folder, tiny_model("full", tokenizer), tokenizer)
    return folder


def start_planner(env: dict[str, str], params: Path, log: Path, *ros_args: str) -> subprocess.Popen:
    """The planner entry point with a parameter file; returns once it waits for an instruction."""
    with log.open("a") as out:
        process = subprocess.Popen([str(PLANNER), "--ros-args", "--params-file", str(params), *ros_args],
                                   env=env, stdout=out, stderr=subprocess.STDOUT)
    wait_for_text(log, "waiting for an instruction", 90, process)
    return process


def stop_process(process: subprocess.Popen, signum: int = signal.SIGINT, timeout: float = 15) -> int:
    """Send ``signum`` and wait for the exit code."""
    process.send_signal(signum)
    return process.wait(timeout=timeout)


def rss_mib(pid: int) -> float:
    """Resident memory of a process (VmRSS), in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise ValueError(f"no VmRSS for process {pid}")


def detections_json(stamp_ns: int, width: int, height: int, boxes: list[dict[str, Any]] | None = None) -> str:
    boxes = [{"label": "Apple", "score": 0.9, "bbox": [10, 10, 60, 80]}] if boxes is None else boxes
    return json.dumps({"stamp": ns_to_stamp(stamp_ns), "frame_id": "camera", "width": width, "height": height,
                       "detections": boxes})


class Robot:
    """The robot's side of the planner's topics (default names, reliable camera), in its own rclpy context."""

    def __init__(self, domain: int, name: str = "robot") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import Image
        from std_msgs.msg import String

        from hapfi_ros.nodes.qos import EVERY_MESSAGE, LATCHED, RELIABLE

        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.String = String
        self.instruction_pub = self.node.create_publisher(String, INSTRUCTION, LATCHED)
        self.episode_pub = self.node.create_publisher(String, EPISODE, LATCHED)
        self.image_pub = self.node.create_publisher(Image, CAMERA, RELIABLE)
        self.detections_pub = self.node.create_publisher(String, DETECTIONS, RELIABLE)
        self.executed_pub = self.node.create_publisher(String, EXECUTED, EVERY_MESSAGE)
        self.replies: list[dict[str, Any]] = []
        self.diagnostics: list[dict[str, str]] = []
        self.node.create_subscription(String, SUBGOAL, lambda msg: self.replies.append(json.loads(msg.data)),
                                      EVERY_MESSAGE)
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS, lambda msg: self.diagnostics.extend(
            {value.key: value.value for value in status.values} for status in msg.status), RELIABLE)

    def wait_for_planner(self, timeout: float = 30) -> None:
        """Until a planner subscribes to every input and publishes sub-goals (discovery done)."""
        publishers = (self.instruction_pub, self.image_pub, self.detections_pub, self.executed_pub)
        self.wait_until(lambda: all(pub.get_subscription_count() for pub in publishers)
                        and self.node.count_publishers(f"/{SUBGOAL}") > 0, timeout, "planner discovered")

    def text(self, publisher, text: str) -> None:
        publisher.publish(self.String(data=text))

    def frame(self, stamp_ns: int, rgb: np.ndarray, boxes: list[dict[str, Any]] | None = None) -> None:
        """An image and its detections with the same stamp."""
        self.image_pub.publish(image_message(rgb, stamp_ns))
        self.text(self.detections_pub, detections_json(stamp_ns, rgb.shape[1], rgb.shape[0], boxes))

    def report(self, subgoal: dict[str, Any], stamp_ns: int, success: bool = True) -> None:
        self.text(self.executed_pub, json.dumps({**subgoal, "success": success, "stamp": ns_to_stamp(stamp_ns)}))

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))

    def wait_until(self, condition: Callable[[], bool], timeout: float, what: str,
                   resend: Callable[[], None] | None = None, resend_every_s: float = 0.25) -> None:
        """Spin until ``condition()``; call ``resend`` at once and every ``resend_every_s`` meanwhile."""
        end = time.monotonic() + timeout
        next_resend = time.monotonic()
        while not condition():
            if time.monotonic() > end:
                raise AssertionError(f"{what}: not within {timeout} s (replies {self.replies[-3:]}, "
                                     f"diagnostics {self.diagnostics[-1:]})")
            if resend is not None and time.monotonic() >= next_resend:
                resend()
                next_resend = time.monotonic() + resend_every_s
            self.executor.spin_once(timeout_sec=0.05)

    def fresh_diagnostics(self, condition: Callable[[dict[str, str]], bool], timeout: float) -> dict[str, str]:
        """The first /diagnostics published from now on that satisfies ``condition``."""
        seen = len(self.diagnostics)
        self.wait_until(lambda: any(condition(d) for d in self.diagnostics[seen:]), timeout, "diagnostics")
        return next(d for d in self.diagnostics[seen:] if condition(d))

    def close(self) -> None:
        import rclpy

        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def drive_load(robot: Robot, frames: int, size: int = 300, seed: int = 0, fps: float = 30.0,
               report_every_s: tuple[float, float] = (1.0, 2.0), answer_timeout: float = 60.0) -> dict[str, Any]:
    """Publish ``frames`` camera+detections frames as fast as possible, stamped at ``fps`` (stamp time).

    An instruction opens the episode and its first frame is answered (step 0) before the others go out;
    an executed report (stamped just before the next frame) comes every 1 to 2 s of stamp time. Returns
    what was sent and every reply; waits until each report is answered (or ``answer_timeout``).
    """
    rng = random.Random(seed)
    pixels = np.random.default_rng(seed).integers(0, 256, (4, size, size, 3), dtype=np.uint8)
    images = [image_message(rgb, 0) for rgb in pixels]  # stamped in place: no per-frame buffer copies
    period_ns = int(NS_PER_S / fps)
    start_ns = 1_000 * NS_PER_S
    next_report_ns = start_ns + int(rng.uniform(*report_every_s) * NS_PER_S)
    reports = 0
    robot.replies.clear()
    robot.text(robot.instruction_pub, "Put a washed apple in the fridge.")
    # As a robot does, wait for sub-goal 0 before the flood: the instruction travels on its own topic and
    # was seen to reach the planner after frames and reports sent later (one run in two after the bad-input
    # test); a report the planner takes before the instruction belongs to the previous episode.
    set_stamp(images[0], start_ns)

    def first_frame() -> None:  # again and again: a frame that came before the instruction was reset away
        robot.image_pub.publish(images[0])
        robot.text(robot.detections_pub, detections_json(start_ns, size, size))

    robot.wait_until(lambda: any(reply["step"] == 0 for reply in robot.replies), answer_timeout, "step 0",
                     resend=first_frame)
    del robot.replies[:next(index for index, reply in enumerate(robot.replies) if reply["step"] == 0)]
    started = time.monotonic()
    for index in range(1, frames):
        stamp_ns = start_ns + index * period_ns
        if stamp_ns >= next_report_ns:
            robot.report({"action": "PickupObject", "object": "Apple", "receptacle": "empty"}, stamp_ns - 1)
            reports += 1
            next_report_ns += int(rng.uniform(*report_every_s) * NS_PER_S)
        image = images[index % len(images)]
        set_stamp(image, stamp_ns)
        robot.image_pub.publish(image)
        robot.text(robot.detections_pub, detections_json(stamp_ns, size, size))
        robot.executor.spin_once(timeout_sec=0)
    published_s = time.monotonic() - started
    robot.wait_until(lambda: len(robot.replies) >= reports + 1, answer_timeout, f"{reports + 1} answers")
    robot.spin(0.5)  # a second answer to any step would arrive now
    return {"frames": frames, "reports": reports, "replies": list(robot.replies), "published_s": published_s}
