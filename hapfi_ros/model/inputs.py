"""Camera images and detections (the ``detections`` JSON) to the model's inputs O_k and B_k, as numpy arrays
(no torch here: the onnxruntime planner runs without it; training converts with ``torch.from_numpy``)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from hapfi_ros.errors import InvalidInput
from hapfi_ros.vocab import class_id_of_label


def image_input(rgb: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB image -> (3, size, size) float32 in [0, 1], resized with INTER_AREA."""
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        described = f"{rgb.dtype} array of shape {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
        raise InvalidInput(f"an RGB image must be a (height, width, 3) uint8 array, got a {described}")
    if rgb.shape[:2] != (size, size):
        rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32) / np.float32(255.0)


def box_mask(detections: Sequence[Mapping], width: int, height: int, size: int,
             score_threshold: float = 0.0) -> np.ndarray:
    """Detections in pixels of a width x height image -> (size, size) int64 class-id mask B_k.

    0 = nothing, OBJECT_INDEX[label] inside a box. Unknown labels and scores below the threshold are
    skipped, boxes are clipped to the image, and where boxes overlap the smaller one is drawn on top.
    """
    if width <= 0 or height <= 0:
        raise InvalidInput(f"image width and height must be positive, got {width} x {height}")
    scale_x, scale_y = size / width, size / height
    boxes: list[tuple[int, int, int, int, int]] = []  # (class id, x0, y0, x1, y1) in mask pixels
    for number, detection in enumerate(detections):
        try:
            score = float(detection.get("score", 1.0))
            x0, y0, x1, y1 = (float(value) for value in detection["bbox"])
        except (AttributeError, KeyError, TypeError, ValueError):
            raise InvalidInput(f"detection {number} must be an object with a numeric 'score' and 'bbox': "
                               f"[x_min, y_min, x_max, y_max] in pixels, got {detection!r:.120}") from None
        class_id = class_id_of_label(detection.get("label"))
        if class_id is None or score < score_threshold or not all(map(math.isfinite, (x0, y0, x1, y1))):
            continue
        left, right = max(0, math.floor(x0 * scale_x)), min(size, math.ceil(x1 * scale_x))
        top, bottom = max(0, math.floor(y0 * scale_y)), min(size, math.ceil(y1 * scale_y))
        if right > left and bottom > top:
            boxes.append((class_id, left, top, right, bottom))
    mask = np.zeros((size, size), dtype=np.int64)
    for class_id, left, top, right, bottom in sorted(boxes, key=lambda b: -(b[3] - b[1]) * (b[4] - b[2])):
        mask[top:bottom, left:right] = class_id
    return mask
