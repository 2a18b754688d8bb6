"""The debug image: the drawing function without ROS, and ``hapfi/debug_image`` from a planner process over
real Fast DDS (drawn only while someone subscribes)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from hapfi_ros.debug_image import IGNORED_BOX, LINE_PX, MIN_WIDTH, USED_BOX, WARNING_TEXT, draw_debug_image, panel_lines
from hapfi_ros.nodes.qos import CAMERA_PUBLISHER, EVERY_MESSAGE
from hapfi_ros.ros_io import Detections, ExecutedReport
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.topics import DEBUG_IMAGE, SUBGOAL

from .ros_helpers import (
    BIN,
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

ROOT = Path(__file__).resolve().parents[1]
REPLY = {"step": 3, "action": "PutObject", "object": "Apple", "receptacle": "Fridge",
         "scores": {"action": 0.98, "object": 0.91, "receptacle": 0.97}, "stamp": {"sec": 12, "nanosec": 5}}
REFUSED = ExecutedReport(SubGoal("PutObject", "Apple", "Fridge"), False, 1, reason="inside_closed")


def boxes(*items: tuple[str, float, list[float]], width: int | None = None) -> Detections:
    return Detections(0, "camera", width, width, tuple({"label": label, "score": score, "bbox": bbox}
                                                       for label, score, bbox in items))


def test_the_frame_is_scaled_up_to_a_readable_width_with_a_panel_below():
    rgb = np.random.default_rng(0).integers(0, 256, (100, 120, 3), dtype=np.uint8)
    picture = draw_debug_image(rgb, None, REPLY)
    assert picture.dtype == np.uint8 and picture.shape == (400 + LINE_PX * 4 + 8, MIN_WIDTH, 3)
    assert np.array_equal(picture[:400:4, ::4], rgb)  # the frame itself, each pixel 4 x 4
    large = np.zeros((480, 640, 3), np.uint8)
    assert draw_debug_image(large, None, REPLY).shape[:2] == (480 + LINE_PX * 4 + 8, 640)  # kept as it is


def test_boxes_are_drawn_where_the_detections_say_grey_when_the_model_ignores_them():
    rgb = np.zeros((300, 300, 3), np.uint8)
    # Detections of a 600-pixel-wide image: in the 300-pixel frame, scaled 2x to 600 pixels, at the same place.
    detections = boxes(("Apple", 0.9, [100, 300, 200, 500]), ("person", 0.9, [400, 100, 500, 200]),
                       ("Mug", 0.1, [400, 400, 500, 500]), width=600)
    picture = draw_debug_image(rgb, detections, REPLY, score_threshold=0.5)
    assert tuple(picture[400, 100]) == USED_BOX and tuple(picture[450, 199]) == USED_BOX  # left and right edges
    assert tuple(picture[150, 500]) == IGNORED_BOX  # unknown label
    assert tuple(picture[450, 400]) == IGNORED_BOX  # below score_threshold
    assert not picture[300:350, 300:350].any()  # nothing drawn between the boxes


def test_the_panel_gives_the_step_the_sub_goal_its_scores_and_the_last_refusal():
    lines = [text for text, _ in panel_lines(REPLY, REFUSED)]
    assert lines == ["step 3: PutObject Apple -> Fridge", "scores action 0.98  object 0.91  receptacle 0.97",
                     "frame 12.000 s", "last refusal: PutObject Apple -> Fridge (inside_closed)"]
    failed = ExecutedReport(SubGoal("PickupObject", "Mug"), False, 1)
    assert panel_lines({**REPLY, "stale_frame": True}, failed)[2:] == [
        ("frame 12.000 s  STALE (no fitting frame in time)", WARNING_TEXT),
        ("last refusal: PickupObject Mug (failed, no reason given)", WARNING_TEXT)]
    assert panel_lines(REPLY, None)[-1][0] == "last refusal: none this episode"
    rgb = np.zeros((300, 300, 3), np.uint8)
    quiet, refused = draw_debug_image(rgb, None, REPLY), draw_debug_image(rgb, None, REPLY, REFUSED)
    assert (refused[600:] == WARNING_TEXT).all(axis=-1).any() and not (quiet[600:] == WARNING_TEXT).all(axis=-1).any()


def test_the_foxglove_layout_shows_the_debug_image_beside_the_sub_goals():
    layout = json.loads((ROOT / "docs" / "foxglove_layout.json").read_text())
    panels = layout["configById"]
    assert [panel["imageMode"]["imageTopic"] for name, panel in panels.items() if name.startswith("Image!")] == [
        f"/{DEBUG_IMAGE}"]
    assert f"/{SUBGOAL}" in [panel["topicPath"] for name, panel in panels.items() if name.startswith("RawMessages!")]

    def leaves(node) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("checkpoint"))


@needs_entry_points(PLANNER)
def test_a_subscriber_gets_the_debug_image_of_each_step_stamped_as_its_frame(tmp_path, checkpoint):
    """Real DDS across processes: the planner draws hapfi/debug_image once someone subscribes."""
    from sensor_msgs.msg import Image

    domain = next(DOMAINS)
    params = planner_params(tmp_path / "params.yaml", checkpoint)
    env = {**ros_env(tmp_path, domain), "PYTHONFAULTHANDLER": "1"}  # a crash at exit shows where
    planner = start_planner(env, params, tmp_path / "planner.log")
    robot = Robot(domain)
    try:
        images: list[Image] = []
        robot.node.create_subscription(Image, DEBUG_IMAGE, images.append, CAMERA_PUBLISHER)
        robot.wait_for_planner()
        robot.wait_until(lambda: robot.node.count_publishers(f"/{DEBUG_IMAGE}") > 0, 10, "debug image publisher")
        robot.text(robot.instruction_pub, "Put a washed apple in the fridge.")
        rgb = np.full((60, 80, 3), 90, np.uint8)
        robot.wait_until(lambda: robot.replies, 20, "step 0", resend=lambda: robot.frame(7_000_000_123, rgb))
        robot.wait_until(lambda: images, 10, "a debug image")
        image = images[0]
        assert (image.header.stamp.sec, image.header.stamp.nanosec, image.header.frame_id) == (7, 123, "camera")
        assert (image.encoding, image.width, image.height) == ("rgb8", MIN_WIDTH, 360 + LINE_PX * 4 + 8)
        pixels = np.frombuffer(image.data, np.uint8).reshape(image.height, image.width, 3)
        assert (pixels[200, 300] == 90).all()  # the frame's own pixels
        assert (pixels[30:480, 30:360] == USED_BOX).all(axis=-1).any()  # the Apple box, scaled 6x
    finally:
        robot.close()
        assert stop_process(planner) == 0, (tmp_path / "planner.log").read_text()


@pytest.mark.skipif("HAPFI_DEBUG_IMAGE_PNG" not in os.environ,
                    reason="by hand: HAPFI_DEBUG_IMAGE_PNG=docs/debug_image.png writes the docs' screenshot")
def test_capture_the_docs_screenshot_from_the_closed_loop(tmp_path):
    """The shipped planner and alfred_sim on bundled bags over DDS: the debug image of the step after the
    first refusal, found by its frame's stamp."""
    import cv2
    from sensor_msgs.msg import Image

    from hapfi_ros.nodes.qos import CAMERA_PUBLISHER
    from hapfi_ros.paths import find_shipped_model, find_shipped_path
    from hapfi_ros.topics import EXECUTED

    domain = next(DOMAINS)
    env = ros_env(tmp_path, domain)
    planner = start_planner(env, planner_params(tmp_path / "params.yaml", find_shipped_model("hapfi-full")),
                            tmp_path / "planner.log")
    robot = Robot(domain, "capture")
    try:
        refusals: list[int] = []  # the steps refused, in order
        robot.node.create_subscription(robot.String, EXECUTED, lambda msg: refusals.extend(
            [report["step"]] if (report := json.loads(msg.data)).get("reason") else []), EVERY_MESSAGE)
        images: dict[tuple[int, int], Image] = {}
        robot.node.create_subscription(Image, DEBUG_IMAGE, lambda msg: images.setdefault(
            (msg.header.stamp.sec, msg.header.stamp.nanosec), msg), CAMERA_PUBLISHER)

        def after_refusal() -> Image | None:
            stamps = [reply["stamp"] for reply in robot.replies if refusals and reply["step"] == refusals[0] + 1]
            return next((images.get((stamp["sec"], stamp["nanosec"])) for stamp in stamps), None)

        with (tmp_path / "sim.log").open("w") as log:
            sim = subprocess.Popen([str(BIN / "alfred_sim"), "--episode", str(find_shipped_path("bags")),
                                    "--limit", "3", "--failure-rate", "1", "--seed", "5", "--timeout", "30"],
                                   env=env, stdout=log, stderr=subprocess.STDOUT)
        robot.wait_until(lambda: after_refusal() is not None or sim.poll() is not None, 300, "a refusal")
        sim.kill()
        sim.wait()
        message = after_refusal()
        assert message is not None, (tmp_path / "sim.log").read_text()[-3000:]
        pixels = np.frombuffer(message.data, np.uint8).reshape(message.height, message.width, 3)
        assert cv2.imwrite(os.environ["HAPFI_DEBUG_IMAGE_PNG"], pixels[..., ::-1])
    finally:
        robot.close()
        assert stop_process(planner) == 0, (tmp_path / "planner.log").read_text()
