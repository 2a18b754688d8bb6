"""Pairing across processes over real Fast DDS, as a user meets it: a camera without a detector."""

from __future__ import annotations

import numpy as np

from hapfi_ros.nodes.messages import image_message
from hapfi_ros.topics import DIAGNOSTICS

from .ros_helpers import (
    DOMAINS,
    NS_PER_S,
    PLANNER,
    Robot,
    needs_entry_points,
    planner_params,
    ros_env,
    start_planner,
    stop_process,
    tiny_checkpoint,
    wait_for_text,
)
from .test_lifecycle_nodes import set_parameter

PICKUP = {"action": "PickupObject", "object": "Apple", "receptacle": "empty"}


@needs_entry_points(PLANNER)
def test_a_camera_without_a_detector_is_named_until_detections_are_not_required(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    from hapfi_ros.nodes.qos import RELIABLE

    domain = next(DOMAINS)
    params = planner_params(tmp_path / "params.yaml", tiny_checkpoint(tmp_path / "checkpoint"), frame_timeout_s=0.5)
    log = tmp_path / "planner.log"
    planner = start_planner(ros_env(tmp_path, domain), params, log)
    robot = Robot(domain)
    try:
        statuses: list[tuple[bytes, str]] = []
        robot.node.create_subscription(DiagnosticArray, DIAGNOSTICS, lambda msg: statuses.extend(
            (status.level, status.message) for status in msg.status), RELIABLE)
        robot.wait_for_planner()
        robot.text(robot.instruction_pub, "Put a washed apple in the fridge.")
        rgb = np.zeros((30, 40, 3), np.uint8)
        robot.wait_until(lambda: robot.replies, 20, "step 0",
                         resend=lambda: robot.image_pub.publish(image_message(rgb, NS_PER_S)))
        assert robot.replies[0]["stale_frame"]
        wait_for_text(log, "step 0: frame at 1.000 s has no detections within sync_slop_s=0.02 s; is the detector "
                      "running on /detections? No detections since the instruction", 10)
        robot.wait_until(lambda: (DiagnosticStatus.WARN, "stale_frame_steps: 1 of 1 steps in the last 30 s (no "
                                  "detections within sync_slop_s)") in statuses, 10, "WARN naming the counter")
        assert set_parameter(robot, "detections_required", False).successful
        robot.report(PICKUP, 2 * NS_PER_S)
        robot.wait_until(lambda: len(robot.replies) == 2, 20, "step 1",
                         resend=lambda: robot.image_pub.publish(image_message(rgb, 3 * NS_PER_S)))
        assert robot.replies[1]["step"] == 1 and "stale_frame" not in robot.replies[1]  # the frame alone, at once
    finally:
        robot.close()
        assert stop_process(planner) == 0, log.read_text()
