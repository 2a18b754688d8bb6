"""The ``hapfi/debug_image`` picture: what the planner saw at a step and what it made of it.

A plain function of arrays and the session's values (no ROS): the step's frame, scaled up to at least
:data:`MIN_WIDTH` pixels wide so that labels stay readable on small frames (ALFRED's are 300 x 300), each
detection box with its label and score (grey: a box the model ignores, its label unknown or its score
below the threshold), and under the frame a panel with the step, its sub-goal and scores, whether the
frame was stale, and the episode's last failed report with its reason.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from hapfi_ros.ros_io import Detections, ExecutedReport
from hapfi_ros.vocab import class_id_of_label

MIN_WIDTH = 480
FONT = cv2.FONT_HERSHEY_SIMPLEX
FONT_SCALE = 0.5
LINE_PX = 20
USED_BOX = (40, 220, 40)
IGNORED_BOX = (150, 150, 150)
TEXT = (255, 255, 255)
WARNING_TEXT = (255, 190, 60)
PANEL = (32, 32, 32)


def _subgoal_text(values: Mapping[str, Any]) -> str:
    receptacle = values.get("receptacle", "empty")
    return " ".join(str(values[key]) for key in ("action", "object") if key in values) + (
        "" if receptacle == "empty" else f" -> {receptacle}")


def panel_lines(reply: Mapping[str, Any], failure: ExecutedReport | None) -> list[tuple[str, tuple[int, int, int]]]:
    """The panel's lines and their colours: the step and sub-goal, its scores, the frame's stamp, the last
    failed report."""
    scores = reply.get("scores", {})
    stamp = reply.get("stamp")
    frame = "no frame" if stamp is None else f"frame {stamp['sec'] + stamp['nanosec'] / 1e9:.3f} s"
    lines = [(f"step {reply.get('step', '?')}: {_subgoal_text(reply)}", TEXT),
             ("scores " + "  ".join(f"{key} {value:.2f}" for key, value in scores.items()), TEXT),
             (frame + ("  STALE (no fitting frame in time)" if reply.get("stale_frame") else ""),
              WARNING_TEXT if reply.get("stale_frame") else TEXT)]
    if failure is None:
        lines.append(("last refusal: none this episode", TEXT))
    else:
        reason = failure.reason or "failed, no reason given"
        lines.append((f"last refusal: {_subgoal_text(failure.subgoal.to_dict())} ({reason})", WARNING_TEXT))
    return lines


def draw_debug_image(rgb: np.ndarray, detections: Detections | None, reply: Mapping[str, Any],
                     failure: ExecutedReport | None = None, score_threshold: float = 0.0) -> np.ndarray:
    """The debug image, (H', W', 3) uint8 RGB, of a step planned from ``rgb`` ((H, W, 3) uint8) and
    ``detections`` (in pixels of a ``detections.width`` wide image, or of ``rgb`` when that is None), whose
    ``hapfi/subgoal`` reply is ``reply``; ``failure``: the episode's last report with success false."""
    height, width = rgb.shape[:2]
    scale = max(1, math.ceil(MIN_WIDTH / width))
    picture = cv2.resize(np.ascontiguousarray(rgb), (width * scale, height * scale),
                         interpolation=cv2.INTER_NEAREST)
    if detections is not None:
        box_scale = scale * (width / detections.width if detections.width else 1.0)
        for box in detections.boxes:
            used = class_id_of_label(box["label"]) is not None and box["score"] >= score_threshold
            colour = USED_BOX if used else IGNORED_BOX
            x_min, y_min, x_max, y_max = (round(value * box_scale) for value in box["bbox"])
            cv2.rectangle(picture, (x_min, y_min), (x_max, y_max), colour, 2)
            label = f"{box['label']} {box['score']:.2f}"
            (text_width, text_height), _ = cv2.getTextSize(label, FONT, FONT_SCALE, 1)
            top = max(y_min, text_height + 4)
            cv2.rectangle(picture, (x_min, top - text_height - 4), (x_min + text_width + 4, top), colour, -1)
            cv2.putText(picture, label, (x_min + 2, top - 3), FONT, FONT_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
    lines = panel_lines(reply, failure)
    panel = np.full((LINE_PX * len(lines) + 8, picture.shape[1], 3), PANEL, np.uint8)
    for number, (text, colour) in enumerate(lines):
        cv2.putText(panel, text, (6, LINE_PX * (number + 1)), FONT, FONT_SCALE, colour, 1, cv2.LINE_AA)
    return np.concatenate([picture, panel])
