"""Synthetic egocentric episodes for real ALFRED trajectories, with injected failures.

Step n of an episode is "sub-goal n-1 is done; here is what the agent sees": its image is the
frame rendered from the world state after sub-goal n-1 (``render``), its expert label the
next sub-goal. Frames are stamped ``T0 + n s``; the robot's report of sub-goal n-1 comes
``REPORT_LEAD_NS`` before frame n (``executed_reports``).

Failures (``failure_rate`` = P): an episode gets failures with probability P; it then has one,
or two with probability 1/3, at distinct steps drawn among those that can fail:
- wrong navigation (a Navigate): the robot reports the Navigate as done (success false) but
  stands in front of another receptacle of the room; the next frame shows that one and the
  expert's next sub-goal is the same Navigate again (``recovery``);
- drop (a PickupObject): the object slips back where it lay; the next frame shows the hand
  empty and the object on the receptacle, and the expert's next sub-goal picks it up again.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hapfi_ros.alfred.render import (
    PLAIN_STYLE,
    RENDER_VERSION,
    Drawn,
    PlaceView,
    SceneStyle,
    detect,
    frame_labels,
    place_view,
    render_view,
    scene_style,
    stable_hash,
    style_metadata,
)
from hapfi_ros.alfred.scene_table import load_scene_table
from hapfi_ros.alfred.scene_world import SceneRoom, SceneWorldBuilder, world_of
from hapfi_ros.alfred.trajectories import Episode
from hapfi_ros.alfred.world import WorldBuilder, WorldState, initial_world, is_fixed_receptacle
from hapfi_ros.cameras import DEFAULT_SCENE_STYLE, IDENTITY_CAMERA, SCENE_STYLES, CameraSpec, EpisodeCamera
from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.ros_io import ns_to_stamp
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import OBJECT_INDEX

T0_NS = 1_000_000_000
STEP_NS = 1_000_000_000
REPORT_LEAD_NS = 50_000_000
FRAME_ID = "camera"
DEFAULT_SCENE_OBJECTS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "alfred" / "scene_objects.json"
WRONG_NAVIGATION = "wrong_navigation"
DROP = "drop"


@dataclass
class EpisodeStep:
    step: int
    stamp_ns: int
    image: np.ndarray
    detections: dict
    expert: SubGoal
    recovery: bool = False
    #: ``render.frame_labels`` of a rendered frame (training only; bags do not carry it).
    labels: dict | None = None


@dataclass
class SyntheticEpisode:
    metadata: dict
    instruction: str
    steps: list[EpisodeStep] = field(default_factory=list)

    @property
    def episode_id(self) -> str:
        return str(self.metadata["episode"])


def step_stamp(step: int) -> int:
    return T0_NS + step * STEP_NS


def detections_message(stamp_ns: int, size: tuple[int, int], detections: list[dict]) -> dict:
    """The detections JSON object (as ``ros_io.parse_detections`` reads it); ``size`` is (width, height)."""
    return {"stamp": ns_to_stamp(stamp_ns), "frame_id": FRAME_ID, "width": size[0], "height": size[1],
            "detections": detections}


def expert_message(episode: SyntheticEpisode, step: EpisodeStep) -> dict[str, Any]:
    """The ``alfred/expert_subgoal`` JSON of one step."""
    extra: dict[str, Any] = {"episode": episode.episode_id, "step": step.step}
    message = step.expert.to_dict(**extra)
    if step.recovery:
        message["recovery"] = True
    return message


def executed_reports(episode: SyntheticEpisode) -> list[tuple[int, dict[str, Any]]]:
    """``(stamp_ns, hapfi/executed JSON)`` for every sub-goal but the final Stop: the report of step
    n-1 comes just before frame n; it says success false where the next step recovers from it."""
    reports = []
    for previous, step in zip(episode.steps, episode.steps[1:], strict=False):
        stamp = step.stamp_ns - REPORT_LEAD_NS
        reports.append((stamp, previous.expert.to_dict(
            success=not step.recovery, stamp=ns_to_stamp(stamp), episode=episode.episode_id, step=previous.step)))
    return reports


def load_scene_objects(path: str | Path | None = None, alfred_dir: str | Path | None = None) -> dict[str, list[str]]:
    """The object types present in each floor plan: ``path``, else the ``scene_objects.json`` beside the ALFRED
    data ``alfred_dir`` (a json folder or archive) where there is one, else the shared data's."""
    beside = Path(alfred_dir).parent / "scene_objects.json" if alfred_dir is not None else None
    if path is None:
        path = beside if beside is not None and beside.is_file() else DEFAULT_SCENE_OBJECTS
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"scene objects not found: {path} (pass the scene_objects.json of the ALFRED data)")
    data = read_json_object(path.read_text(), f"{path} (floor plan -> list of object types)")
    if not all(isinstance(v, list) for v in data.values()):
        raise InvalidInput(f"{path}: expected a JSON object of floor plan -> list of object types")
    return {str(plan): [str(name) for name in names] for plan, names in data.items()}


def plan_failures(episode: Episode, rng: np.random.Generator, failure_rate: float,
                  receptacles: list[str]) -> dict[int, str]:
    """Which plan steps fail and how (at most two per episode)."""
    if not 0.0 <= failure_rate <= 1.0:
        raise InvalidInput(f"failure rate must be between 0 and 1, got {failure_rate}")
    if rng.random() >= failure_rate:
        return {}
    candidates = []
    for index, step in enumerate(episode.steps):
        action = step.subgoal.action
        if action == "Navigate" and is_fixed_receptacle(step.subgoal.object) and len(receptacles) > 2:
            candidates.append((index, WRONG_NAVIGATION))
        elif action == "PickupObject":
            candidates.append((index, DROP))
    if not candidates:
        return {}
    count = min(len(candidates), 2 if rng.random() < 1 / 3 else 1)
    chosen = rng.choice(len(candidates), size=count, replace=False)
    return dict(candidates[int(i)] for i in sorted(chosen))


def episode_rng(episode: Episode, seed: int) -> np.random.Generator:
    """The random stream of one episode's world, failures and frames: the same for (episode, seed) everywhere."""
    return np.random.default_rng([seed, stable_hash(episode.episode_id)])


def camera_rng(seed: int, episode_id: str) -> np.random.Generator:
    """The random stream of one episode's camera: its own, so a camera changes no world, failure or detection."""
    return np.random.default_rng([seed, stable_hash("camera", episode_id)])


@dataclass(frozen=True)
class Appearance:
    """What the frames look like: how the scene is drawn (``--scene-style``, ``render.SCENE_STYLES``) and what
    the camera does to each frame once drawn (``--camera``)."""

    camera: CameraSpec = IDENTITY_CAMERA
    scene_style: str = DEFAULT_SCENE_STYLE

    def __post_init__(self) -> None:
        if self.scene_style not in SCENE_STYLES:
            raise InvalidInput(f"unknown scene style {self.scene_style!r}; expected one of {', '.join(SCENE_STYLES)}")

    def metadata(self) -> dict[str, Any]:
        """What a bag's ``alfred/episode`` metadata records of it."""
        return {"camera": self.camera.name, **style_metadata(self.scene_style)}


def through_camera(episode: SyntheticEpisode, camera: CameraSpec) -> SyntheticEpisode:
    """``episode`` (e.g. read from a bag) with every frame seen through ``camera``, its stream drawn from the
    episode's own seed (``metadata["seed"]``, 0 without) as ``render_episode`` draws it; the rest unchanged."""
    seeing = camera.for_episode(camera_rng(int(episode.metadata.get("seed", 0)), episode.episode_id))
    for step in episode.steps:
        step.image = seeing(step.image)
    return episode


def wrong_place(state: WorldState, intended: str, rng: np.random.Generator) -> str:
    """Where a wrong navigation ends: a receptacle of the room other than ``intended`` and the current place."""
    others = [name for name in state.receptacles if name not in (intended, state.place)]
    return others[int(rng.integers(len(others)))]


@dataclass
class FrameRenderer:
    """Draws the world states of one episode: one camera layout per place, detector noise per frame."""

    episode_key: int
    #: The room's receptacles (``WorldState.receptacles`` of the initial state).
    receptacles: list[str]
    #: Classes of the floor plan, the detector's false positives.
    scene_labels: list[str]
    size: int
    #: What the camera does to each frame once drawn (None: the frames as drawn).
    camera: EpisodeCamera | None = None
    style: SceneStyle = PLAIN_STYLE
    views: dict[str, PlaceView] = field(default_factory=dict)

    @classmethod
    def for_episode(cls, episode: Episode, seed: int, size: int, receptacles: list[str],
                    scene: list[str], appearance: Appearance | None = None) -> FrameRenderer:
        """The renderer of ``episode`` at ``seed``: size x size frames of a room with these receptacles, looking
        as ``appearance`` says (default ``Appearance()``: the frames as drawn)."""
        if size < 16:
            raise InvalidInput(f"image size must be at least 16 pixels, got {size}")
        appearance = appearance or Appearance()
        camera = None if appearance.camera.is_identity else appearance.camera.for_episode(
            camera_rng(seed, episode.episode_id))
        key = stable_hash(seed, episode.episode_id)
        return cls(key, receptacles, sorted(name for name in set(scene) if name in OBJECT_INDEX), size, camera,
                   scene_style(appearance.scene_style, key))

    def render(self, state: WorldState, stamp_ns: int,
               rng: np.random.Generator) -> tuple[np.ndarray, dict, list[Drawn]]:
        """The frame of ``state``, its detections message (what a bag holds) and the things drawn."""
        view = self.views.get(state.place)
        if view is None:
            view = self.views[state.place] = place_view(self.episode_key, state.place, self.receptacles)
        image, drawn = render_view(state, view, self.size, rng, self.style)
        detections = detect(drawn, self.size, rng, self.scene_labels)
        if self.camera is not None:
            image = self.camera(image)
        return image, detections_message(stamp_ns, (self.size, self.size), detections), drawn


def render_episode(episode: Episode, seed: int, size: int = 300, failure_rate: float = 0.0,
                   scene_objects: dict[str, list[str]] | None = None,
                   appearance: Appearance | None = None, world: str | None = None) -> SyntheticEpisode:
    """Render one episode: deterministic for (episode, seed, size, failure_rate, appearance, world); the
    appearance changes the frames only. ``world`` (``scene_world.WORLDS``): ``scene``, the episode's own ALFRED
    room (``scene_world``, drawn class by class as the closed loop draws it), or ``plan``, the one inferred
    from the plan; None: scene where the episode carries its scene."""
    scene_objects = load_scene_objects() if scene_objects is None else scene_objects
    scene = scene_objects.get(episode.floor_plan, [])
    rng = episode_rng(episode, seed)
    builder: WorldBuilder
    world = world_of(episode, world)
    if world == "scene":
        builder = SceneWorldBuilder(episode, SceneRoom(episode.floor_plan, load_scene_table(), scene), rng)
        state = builder.initial_state()
    else:
        state, builder = initial_world(episode, scene, rng)
    appearance = appearance or Appearance()
    renderer = FrameRenderer.for_episode(episode, seed, size, state.class_view().receptacles, scene, appearance)
    failures = plan_failures(episode, rng, failure_rate, state.receptacles)
    plan: list[tuple[int, SubGoal, bool, str | None]] = []
    for index, step in enumerate(episode.steps):
        plan.append((index, step.subgoal, False, failures.get(index)))
        if index in failures:
            plan.append((index, step.subgoal, True, None))
    steps: list[EpisodeStep] = []
    injected = []
    for number, (index, subgoal, recovery, failure) in enumerate(plan):
        stamp = step_stamp(number)
        image, detections, drawn = renderer.render(state.class_view(), stamp, rng)
        steps.append(EpisodeStep(number, stamp, image, detections, subgoal, recovery,
                                 frame_labels(state.class_view(), drawn, size)))
        after = builder.apply(state, index, subgoal)
        if failure == WRONG_NAVIGATION:
            shown = wrong_place(state, after.place if world == "scene" else subgoal.object, rng)
            after.location = after.place = shown
            injected.append({"step": number, "kind": failure, "intended": subgoal.object, "shown": shown})
        elif failure == DROP:
            after = state.copy()
            injected.append({"step": number, "kind": failure, "object": subgoal.object})
        state = after
    metadata = {**episode.metadata("synthetic"), "steps": len(steps), "plan_steps": len(episode.steps),
                "failures": injected, "seed": seed, "size": size, "failure_rate": failure_rate,
                "render_version": RENDER_VERSION, **appearance.metadata(), "scene_objects": list(scene),
                "world": world}
    return SyntheticEpisode(metadata, episode.instruction, steps)
