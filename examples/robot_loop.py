# Copyright 2025 hapfi_ros developers. MIT License.
"""A minimal robot loop around the HAPFI planner: the robot's side of the step protocol (docs/design.md §2).

It publishes one instruction, and for every sub-goal the planner answers on ``hapfi/subgoal`` it executes
the sub-goal (:func:`execute`: a stub, replace it with your robot's skills) and reports the outcome on
``hapfi/executed`` with the step it completes, ``success`` and a ``reason`` where it could not start it.
It stops at ``Stop`` or after ``max_steps`` sub-goals. The camera and the detector are your robot's
drivers, publishing on ``camera/image_raw`` and ``detections`` beside it (docs/interfaces.md).

    source .ros-ws/setup.bash                    # or a ROS 2 Jazzy workspace with hapfi_ros built
    ros2 run hapfi_ros planner                   # in another terminal, beside the camera and the detector
    python3 examples/robot_loop.py --ros-args -p instruction:="put a washed apple in the fridge"
"""

from __future__ import annotations

import json
import sys
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import String

from hapfi_ros.nodes.qos import EVERY_MESSAGE, LATCHED
from hapfi_ros.ros_io import ns_to_stamp
from hapfi_ros.topics import EXECUTED, INSTRUCTION, SUBGOAL


# ---- REPLACE THIS STUB with your robot's skills ------------------------------------------------------------
def execute(subgoal: dict[str, Any]) -> tuple[bool, str]:
    """Carry out one sub-goal; return (success, reason).

    ``subgoal`` is the planner's JSON: ``action`` (Navigate, PickupObject, PutObject, OpenObject,
    CloseObject, ToggleObjectOn, ToggleObjectOff, SliceObject), ``object`` (for Navigate, the destination)
    and ``receptacle`` (PutObject's; ``"empty"`` otherwise). Return (True, "") when it was carried out,
    (False, "") when it was tried and failed, and (False, reason) when it could not be started because a
    precondition failed (the object is not here, the hand is full, ...): the planner then does not propose
    it again until a sub-goal is carried out. This stub pretends every sub-goal succeeds.
    """
    return True, ""
# ------------------------------------------------------------------------------------------------------------


def executed_report(subgoal: dict[str, Any], success: bool, reason: str, stamp_ns: int) -> dict[str, Any]:
    """The ``hapfi/executed`` JSON for ``subgoal``, finished at ``stamp_ns`` (the clock the camera stamps with)."""
    return {"action": subgoal["action"], "object": subgoal["object"], "receptacle": subgoal["receptacle"],
            "success": success, "reason": reason, "step": subgoal["step"], "stamp": ns_to_stamp(stamp_ns)}


class RobotLoop(Node):
    """Publishes the instruction, executes each sub-goal the planner answers and reports it."""

    def __init__(self) -> None:
        super().__init__("robot_loop")
        self.instruction = self.declare_parameter(
            "instruction", "put a washed apple in the fridge",
            ParameterDescriptor(description="the task, in words")).value
        self.max_steps = self.declare_parameter(
            "max_steps", 50, ParameterDescriptor(description="stop after this many sub-goals")).value
        self.done = Future()
        self.next_step = 0
        # The planner's QoS: the instruction latched (transient local), sub-goals and reports keep-all.
        self.executed_pub = self.create_publisher(String, EXECUTED, EVERY_MESSAGE)
        self.create_subscription(String, SUBGOAL, self.on_subgoal, EVERY_MESSAGE)
        self.instruction_pub = self.create_publisher(String, INSTRUCTION, LATCHED)
        self.instruction_pub.publish(String(data=self.instruction))
        self.get_logger().info(f"instruction: {self.instruction!r}; waiting for the planner's sub-goal 0")

    def on_subgoal(self, msg: String) -> None:
        try:
            subgoal = json.loads(msg.data)
            step, action = subgoal["step"], subgoal["action"]
        except (ValueError, TypeError, KeyError):
            self.get_logger().warning(f"ignoring a sub-goal that is not the planner's JSON: {msg.data[:80]!r}")
            return
        if step != self.next_step:  # an answer of an earlier episode, or one already handled
            return
        self.get_logger().info(f"step {step}: {action} {subgoal['object']} {subgoal['receptacle']}")
        if action == "Stop" or step + 1 >= self.max_steps:
            self.done.set_result(step + 1)
            return
        success, reason = execute(subgoal)
        report = executed_report(subgoal, success, reason, self.get_clock().now().nanoseconds)
        self.executed_pub.publish(String(data=json.dumps(report)))
        self.next_step = step + 1


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = None
    try:
        node = RobotLoop()
        rclpy.spin_until_future_complete(node, node.done)
        if node.done.done():
            node.get_logger().info(f"done after {node.done.result()} sub-goals")
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
