"""Episode bags from ALFRED's real raw frames (for users who have ALFRED's images).

Step n of an episode shows the trajectory's frame ``Step.image_index`` of sub-goal n (the first
frame of that sub-goal: what the agent saw when sub-goal n-1 had finished), read from
``RAW/<split>/<task>/<trial>/raw_images/<image_name>`` as ``.jpg`` or ``.png`` whatever
extension the trajectory's ``images`` list names. No failures are injected.

Detections file (optional; else every frame has an empty detection list): one JSON object
``{"<trial>": {"<image name or stem>": [{"label": "Apple", "score": 0.9, "bbox": [x0, y0, x1, y1]}]}}``,
labels from ``hapfi_ros.vocab.OBJECTS``, boxes in pixels of that image.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from hapfi_ros.alfred.synth import EpisodeStep, SyntheticEpisode, detections_message, step_stamp
from hapfi_ros.alfred.trajectories import episodes_from_trajectory, iter_raw_trajectories
from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.vocab import OBJECT_INDEX

IMAGE_EXTENSIONS = (".jpg", ".png")


def _detection(value: object, where: str) -> dict:
    if not isinstance(value, dict) or not isinstance(value.get("label"), str):
        raise InvalidInput(f"{where}: each detection must be an object with a string 'label'")
    if value["label"] not in OBJECT_INDEX:
        raise InvalidInput(f"{where}: unknown label {value['label']!r} (use a class of hapfi_ros.vocab.OBJECTS)")
    box = value.get("bbox")
    if not (isinstance(box, list) and len(box) == 4 and all(isinstance(v, (int, float)) for v in box)
            and box[0] <= box[2] and box[1] <= box[3]):
        raise InvalidInput(f"{where}: 'bbox' must be [x_min, y_min, x_max, y_max] in pixels, got {box!r:.80}")
    score = value.get("score", 1.0)
    if not isinstance(score, (int, float)):
        raise InvalidInput(f"{where}: 'score' must be a number")
    return {"label": value["label"], "score": float(score), "bbox": list(box)}


def load_detections(path: str | Path) -> dict[str, dict[str, list[dict]]]:
    """Read and check a detections file (format in the module docstring), keyed by trial and image stem."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"detections file not found: {path}")
    data = read_json_object(path.read_text(), f"{path} (expected {{trial: {{image name: [detections]}}}})")
    result: dict[str, dict[str, list[dict]]] = {}
    for trial, frames in data.items():
        if not isinstance(frames, dict):
            raise InvalidInput(f"{path}: {trial!r} must map image names to lists of detections")
        result[trial] = {}
        for image, detections in frames.items():
            if not isinstance(detections, list):
                raise InvalidInput(f"{path}: {trial}/{image} must be a list of detections")
            result[trial][Path(image).stem] = [_detection(d, f"{path}: {trial}/{image}") for d in detections]
    return result


def read_frame(folder: Path, image_name: str) -> np.ndarray:
    """One raw frame as RGB uint8, whether saved as .jpg or .png."""
    stem = Path(image_name).stem
    for extension in IMAGE_EXTENSIONS:
        path = folder / f"{stem}{extension}"
        if path.is_file():
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise InvalidInput(f"{path}: not a readable image")
            return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    raise FileNotFoundError(f"raw frame {stem}.jpg/.png not found in {folder}")


def iter_converted(alfred_dir: str | Path, images_dir: str | Path, split: str,
                   detections: dict[str, dict[str, list[dict]]] | None = None,
                   navigate_target: str = "location") -> Iterator[SyntheticEpisode]:
    """Every episode of a split with its real frames, in trajectory order."""
    images_root = Path(images_dir)
    if not images_root.is_dir():
        raise FileNotFoundError(f"images folder not found: {images_root}")
    detections = detections or {}
    for name, traj in iter_raw_trajectories(alfred_dir, split):
        if "plan" not in traj:
            continue
        episodes = episodes_from_trajectory(traj, name, split, navigate_target)
        if not episodes:
            continue
        trial_dir = Path(name).parent
        frames_dir = images_root / split / trial_dir.parent.name / trial_dir.name / "raw_images"
        image_names = [str(image.get("image_name", "")) for image in traj.get("images", [])]
        if not image_names:
            raise InvalidInput(f"{name}: the trajectory lists no images")
        frames: dict[int, np.ndarray] = {}
        for episode in episodes:
            steps = []
            for number, step in enumerate(episode.steps):
                if step.image_index not in frames:
                    frames[step.image_index] = read_frame(frames_dir, image_names[step.image_index])
                image = frames[step.image_index]
                found = detections.get(trial_dir.name, {}).get(Path(image_names[step.image_index]).stem, [])
                stamp = step_stamp(number)
                height, width = image.shape[:2]
                steps.append(EpisodeStep(number, stamp, image, detections_message(stamp, (width, height), found),
                                         step.subgoal))
            yield SyntheticEpisode(episode.metadata("real"), episode.instruction, steps)


def convert_episodes(alfred_dir: str | Path, images_dir: str | Path, split: str,
                     detections: dict[str, dict[str, list[dict]]] | None = None,
                     navigate_target: str = "location", limit: int | None = None) -> list[SyntheticEpisode]:
    """The first ``limit`` (all if None) episodes of a split with their real frames."""
    if limit is not None and limit < 1:
        raise InvalidInput(f"--limit must be at least 1, got {limit}")
    episodes = []
    for episode in iter_converted(alfred_dir, images_dir, split, detections, navigate_target):
        if limit is not None and len(episodes) >= limit:
            break
        episodes.append(episode)
    return episodes
