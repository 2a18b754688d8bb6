"""The detector-only row ``boxes`` (B_n, B_<n, S_<n, I): trained, loaded and planned with no image encoder, it
reads no pixel: the node's session, ``evaluate --bags`` and ``rollout`` answer the same whatever the frames show."""

import json
import logging

import numpy as np
import pytest

from hapfi_ros.alfred.synth import render_episode
from hapfi_ros.cli import main
from hapfi_ros.nodes.planner_config import load_planner
from hapfi_ros.planning_session import PlanningSession
from hapfi_ros.ros_io import Detections, ExecutedReport
from hapfi_ros.training.trainer import TrainOptions, train

from .conftest import FIXTURE_ALFRED, ROOM
from .test_training import VISUAL_TINY

S = 1_000_000_000


def noise(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A camera for these tests: uniform noise in place of every frame."""
    return rng.integers(0, 256, image.shape, dtype=np.uint8)


@pytest.fixture(scope="module")
def boxes_checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("boxes") / "hapfi-boxes"
    train(TrainOptions(alfred_dir=str(FIXTURE_ALFRED), out=str(out), row="boxes", epochs=1, batch_steps=24,
                       holdout_fraction=0.3, overrides=VISUAL_TINY, progress=False, seed=3, failure_rate=1.0))
    return out


def session_replies(folder, episode, frames: list[np.ndarray]) -> list[dict]:
    """What the planner node's session answers over one episode, its detections without an image size (as
    vision_msgs carries them: in pixels of the paired frame), the expert's sub-goals reported done."""
    planner, config, _ = load_planner(str(folder), "cpu", 0, 0.0, 0)
    session = PlanningSession(planner, uses_vision=config.uses_vision, uses_boxes=config.uses_boxes,
                              logger=logging.getLogger("boxes"))
    replies = session.on_instruction(episode.instruction, 0)
    for number, (step, image) in enumerate(zip(episode.steps, frames, strict=True)):
        stamp = (number + 1) * S
        replies += session.on_image(stamp, image, stamp)
        replies += session.on_detections(Detections(stamp, "camera", None, None, tuple(step.detections["detections"])),
                                         stamp)
        replies += session.on_executed(ExecutedReport(step.expert, True, stamp + S // 2, number), stamp + S // 2)
    return [{key: value for key, value in reply.items() if key not in ("latency_ms", "inference_ms")}
            for reply in replies]


def test_the_row_has_no_image_encoder_and_the_node_plans_the_same_on_noise(boxes_checkpoint, fixture_episodes):
    planner, config, _ = load_planner(str(boxes_checkpoint), "cpu", 0, 0.0, 0)
    assert config.row == "boxes" and planner.model.rgb is None and planner.model.boxes is not None
    assert config.uses_vision and config.uses_visual_history and not config.uses_rgb
    episode = render_episode(fixture_episodes[0], seed=4, size=40, failure_rate=1.0)
    frames = [step.image for step in episode.steps]
    rng = np.random.default_rng(0)
    noisy = [rng.integers(0, 256, image.shape, dtype=np.uint8) for image in frames]
    replies = session_replies(boxes_checkpoint, episode, frames)
    assert [reply["step"] for reply in replies] == list(range(len(frames)))
    assert replies == session_replies(boxes_checkpoint, episode, noisy)
    # The frame still pairs with the detections and sizes them: without it, the session plans nothing.
    planner, config, _ = load_planner(str(boxes_checkpoint), "cpu", 0, 0.0, 0)
    session = PlanningSession(planner, uses_vision=config.uses_vision, uses_boxes=config.uses_boxes)
    session.on_instruction(episode.instruction, 0)
    assert session.on_detections(Detections(S, "camera", None, None, ()), S) == []


def evaluated_through(checkpoint: str, camera: str, limit: int, capsys) -> dict:
    """``hapfi evaluate --json`` of the first ``limit`` bundled bags seen through ``camera``, less the camera's
    name."""
    assert main(["evaluate", "--checkpoint", checkpoint, "--bags", "bags", "--limit", str(limit),
                 "--camera", camera, "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    return {key: value for key, value in result.items() if key != "camera"}


def test_evaluate_and_rollout_give_the_same_results_through_any_camera(boxes_checkpoint, tmp_path, capsys):
    plain, *others = [evaluated_through(str(boxes_checkpoint), camera, 4, capsys)
                      for camera in ("identity", "heldout-sensor", "test.test_boxes_row:noise")]
    assert plain["row"] == "boxes" and plain["recovery_steps"] > 0
    for result in others:
        assert result == plain
    scene_file = tmp_path / "scene_objects.json"
    scene_file.write_text(json.dumps({"FloorPlan1": ROOM}))
    outcomes = []
    for camera in ("identity", "heldout-lens"):
        assert main(["rollout", "--checkpoint", str(boxes_checkpoint), "--alfred-dir", str(FIXTURE_ALFRED),
                     "--split", "train", "--size", "32", "--scene-objects", str(scene_file), "--limit", "3",
                     "--failure-rate", "0.5", "--camera", camera, "--json"]) == 0
        result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        outcomes.append({key: value for key, value in result.items() if key != "camera"})
    assert outcomes[0]["row"] == "boxes" and outcomes[0] == outcomes[1]


def test_the_shipped_row_reads_no_pixels_of_the_bundled_bags(capsys):
    planner, config, _ = load_planner("hapfi-boxes", "cpu", 0, 0.0, 0)
    assert config.row == "boxes" and planner.model.rgb is None
    plain, lens = [evaluated_through("hapfi-boxes", camera, 3, capsys) for camera in ("identity", "heldout-lens")]
    assert plain["steps"] > 0 and plain == lens
