"""Read ALFRED json_2.1.0 trajectories into sub-goal episodes (one per annotation).

A source is a ``json_2.1.0`` folder (``<root>/<split>/<task>/<trial>/traj_data.json``,
or a folder holding ``json_2.1.0``) or one of the ``.tar.xz`` files of the shared data.
"""

from __future__ import annotations

import tarfile
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import CANONICAL_NAME, EMPTY, INTERACTIONS, NAVIGATE_TARGETS, RECEPTACLE_INDEX, TASK_TYPES

TRAJECTORY_FILE = "traj_data.json"
#: What an episode keeps of the trajectory's ``scene`` (``Episode.scene``).
SCENE_FIELDS: tuple[str, ...] = ("object_poses", "object_toggles", "dirty_and_empty", "init_action")


@dataclass(frozen=True)
class Step:
    """One sub-goal of an episode and its link back to the trajectory."""

    subgoal: SubGoal
    high_idx: int
    #: Index into the trajectory's ``images``: the first frame of this step, i.e. what the
    #: agent saw when the previous sub-goal had finished (the last frame for ``Stop``).
    image_index: int
    #: ALFRED's GotoLocation destination the agent is at once this sub-goal is done.
    location: str
    #: Of a Navigate: where ALFRED's next action acts, ``Class|x|y|z`` (its ``coordinateReceptacleObjectId``,
    #: else its object's id), the expert's instance hint; of an interaction: the id of its object; "" where
    #: unknown (``scene_world``).
    target: str = ""


@dataclass(frozen=True)
class Episode:
    """One annotation of one trajectory: the instruction and its sub-goal sequence."""

    episode_id: str
    task_id: str
    task_type: str
    split: str
    annotation_index: int
    instruction: str
    floor_plan: str
    navigate_target: str
    steps: tuple[Step, ...]
    pddl_params: dict[str, Any] = field(default_factory=dict, compare=False)
    #: ALFRED's ``scene`` of the trajectory (``object_poses``, ``object_toggles``, ``dirty_and_empty``,
    #: ``init_action``); {} where unknown (older bags).
    scene: dict[str, Any] = field(default_factory=dict, compare=False)
    #: The annotation's step-by-step instructions (ALFRED's ``high_descs``, stripped, empty ones dropped); as many
    #: as the annotator wrote, which is not always one per GotoLocation/interaction of the plan; () where unknown.
    step_instructions: tuple[str, ...] = field(default=(), compare=False)

    @property
    def subgoals(self) -> list[SubGoal]:
        return [step.subgoal for step in self.steps]

    def metadata(self, source: str = "real") -> dict[str, Any]:
        """The ``alfred/episode`` JSON, with what ``from_metadata`` needs to rebuild the episode
        (ALFRED's ``pddl_params`` and the plan: each step's sub-goal and links)."""
        return {
            "episode": self.episode_id, "task_id": self.task_id, "task_type": self.task_type,
            "split": self.split, "annotation": self.annotation_index,
            "instruction": self.instruction, "floor_plan": self.floor_plan,
            "navigate_target": self.navigate_target, "steps": len(self.steps), "source": source,
            "pddl_params": self.pddl_params,
            "plan": [step.subgoal.to_dict(location=step.location, high_idx=step.high_idx, image_index=step.image_index,
                                          **({"target": step.target} if step.target else {}))
                     for step in self.steps],
            **({"scene": self.scene} if self.scene else {}),
            **({"step_instructions": list(self.step_instructions)} if self.step_instructions else {}),
        }

    @classmethod
    def from_metadata(cls, metadata: dict[str, Any]) -> Episode:
        """The episode whose ``metadata()`` this is (an episode bag's ``alfred/episode``)."""
        if not isinstance(metadata.get("plan"), list) or not isinstance(metadata.get("pddl_params"), dict):
            raise InvalidInput(f"the alfred/episode metadata of {metadata.get('episode', '?')} has no plan and "
                               "pddl_params (a bag rendered before they were added: render it again with hapfi synth)")
        try:
            steps = tuple(Step(SubGoal.from_dict(step), int(step["high_idx"]), int(step["image_index"]),
                               str(step["location"]), str(step.get("target", ""))) for step in metadata["plan"])
            return cls(str(metadata["episode"]), str(metadata["task_id"]), str(metadata["task_type"]),
                       str(metadata["split"]), int(metadata["annotation"]), str(metadata["instruction"]),
                       str(metadata["floor_plan"]), str(metadata["navigate_target"]), steps,
                       dict(metadata["pddl_params"]), dict(metadata.get("scene") or {}),
                       step_instructions_of(metadata.get("step_instructions") or [], "step_instructions"))
        except (KeyError, TypeError, ValueError) as error:
            raise InvalidInput(f"bad alfred/episode metadata of {metadata.get('episode', '?')}: "
                               f"{type(error).__name__}: {error}") from None


@dataclass
class LoadReport:
    """What loading a split found besides the episodes."""

    trajectories: int = 0
    skipped_without_plan: int = 0
    unmapped: Counter = field(default_factory=Counter)


def step_instructions_of(descriptions: Any, what: str) -> tuple[str, ...]:
    """A list of step-by-step instruction texts, stripped, empty ones dropped; anything else is an error."""
    if not isinstance(descriptions, list) or not all(isinstance(text, str) for text in descriptions):
        raise InvalidInput(f"{what} must be a list of texts")
    return tuple(text.strip() for text in descriptions if text.strip())


def object_type(object_id: str) -> str:
    """``Apple|+1|+2|+3`` -> ``Apple``; ``Sink|...|SinkBasin`` -> ``SinkBasin``; sliced pieces too."""
    parts = object_id.split("|")
    name = parts[-1].split("_")[0] if len(parts) > 4 else parts[0]
    return name


def split_folder(root: Path, split: str) -> Path:
    for candidate in (root / split, root / "json_2.1.0" / split):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"no split folder {split!r} under {root} (expected {root}/{split} "
                            f"or {root}/json_2.1.0/{split})")


def iter_raw_trajectories(source: str | Path, split: str) -> Iterator[tuple[str, dict]]:
    """Yield ``(name, traj_data)`` for every trajectory of ``split``, sorted by name."""
    source = Path(source)
    if not source.exists():
        raise FileNotFoundError(f"ALFRED data not found: {source}")
    if source.is_file():
        found: list[tuple[str, dict]] = []
        with tarfile.open(source, "r:*") as archive:
            for member in archive:
                parts = member.name.split("/")
                if member.isfile() and parts[-1] == TRAJECTORY_FILE and split in parts[:-3]:
                    found.append((member.name, read_json_object(archive.extractfile(member).read(), member.name)))
        if not found:
            raise FileNotFoundError(f"{source} holds no {split!r} trajectories")
        yield from sorted(found, key=lambda item: item[0])
        return
    for path in sorted(split_folder(source, split).glob(f"*/*/{TRAJECTORY_FILE}")):
        yield str(path), read_json_object(path.read_bytes(), str(path))


def _field(data: Any, path: str, name: str) -> Any:
    value = data
    for key in path.split("."):
        if isinstance(value, dict) and key in value:
            value = value[key]
        elif isinstance(value, list) and key.isdigit() and int(key) < len(value):
            value = value[int(key)]
        else:
            raise InvalidInput(f"{name}: missing field {path!r}")
    return value


def _canonical(name: str, unmapped: Counter) -> str | None:
    canonical = CANONICAL_NAME.get(name.lower())
    if canonical is None:
        unmapped[name] += 1
    return canonical


def _first_images(images: list[dict], name: str) -> dict[int, int]:
    first: dict[int, int] = {}
    for index, image in enumerate(images):
        first.setdefault(int(_field(image, "low_idx", name)), index)
    return first


def navigate_target_id(high: list[dict], index: int) -> str:
    """``Step.target`` of the GotoLocation ``high[index]``: where the next high-level action acts."""
    if index + 1 >= len(high):
        return ""
    planner = high[index + 1].get("planner_action", {})
    receptacle = planner.get("coordinateReceptacleObjectId")
    if isinstance(receptacle, list) and len(receptacle) == 2 and len(receptacle[1]) == 6:
        x, z, y = receptacle[1][0] / 4, receptacle[1][2] / 4, receptacle[1][4] / 4
        return f"{receptacle[0]}|{x:.2f}|{y:.2f}|{z:.2f}"
    object_id = planner.get("objectId")
    return object_id if isinstance(object_id, str) and object_id.count("|") >= 3 else ""


def raw_steps(traj: dict, name: str, unmapped: Counter) -> list[tuple[str, str, str, int, int, str, str]] | None:
    """The trajectory's sub-goals under the ``location`` convention, with their links.

    Returns ``(action, object, receptacle, high_idx, image_index, location, target)`` tuples, or
    ``None`` where a target does not map into the vocabularies (counted in ``unmapped``).
    """
    high = _field(traj, "plan.high_pddl", name)
    low = _field(traj, "plan.low_actions", name)
    images = traj.get("images") or []
    first_image = _first_images(images, name)
    last_image = max(len(images) - 1, 0)
    first_low_of_high: dict[int, int] = {}
    for low_idx, action in enumerate(low):
        first_low_of_high.setdefault(int(_field(action, "high_idx", name)), low_idx)

    def image_at(low_idx: int) -> int:
        return first_image.get(low_idx, last_image)

    steps: list[tuple[str, str, str, int, int, str, str]] = []
    location = EMPTY
    ok = True
    for high_index, high_action in enumerate(high):
        high_idx = int(_field(high_action, "high_idx", name))
        kind = _field(high_action, "discrete_action.action", name)
        if kind == "GotoLocation":
            destination = _canonical(str(_field(high_action, "discrete_action.args.0", name)), unmapped)
            if destination is None:
                ok = False
                continue
            location = destination
            steps.append(("Navigate", destination, EMPTY, high_idx,
                          image_at(first_low_of_high.get(high_idx, len(low))), location,
                          navigate_target_id(high, high_index)))
            continue
        for low_idx, action in enumerate(low):
            if int(action["high_idx"]) != high_idx:
                continue
            api = _field(action, "api_action", name)
            if api.get("action") not in INTERACTIONS:
                continue
            target = _canonical(object_type(str(_field(api, "objectId", name))), unmapped)
            receptacle = EMPTY
            if api["action"] == "PutObject":
                receptacle = _canonical(object_type(str(_field(api, "receptacleObjectId", name))), unmapped)
                if receptacle is not None and receptacle not in RECEPTACLE_INDEX:
                    unmapped[receptacle] += 1
                    receptacle = None
            if target is None or receptacle is None:
                ok = False
                continue
            steps.append((api["action"], target, receptacle, high_idx, image_at(low_idx), location,
                          str(api["objectId"])))
    final_high = int(_field(high[-1], "high_idx", name)) if high else 0
    steps.append(("Stop", EMPTY, EMPTY, final_high, last_image, location, ""))
    return steps if ok else None


def navigate_to_object(steps: list[tuple]) -> list[tuple]:
    """Rewrite each Navigate destination to the next interaction's target (its receptacle for a Put)."""
    rewritten = list(steps)
    for index, step in enumerate(steps):
        if step[0] != "Navigate":
            continue
        for later in steps[index + 1:]:
            if later[0] in INTERACTIONS:
                target = later[2] if later[0] == "PutObject" else later[1]
                rewritten[index] = ("Navigate", target, *step[2:])
                break
    return rewritten


def with_location_targets(episode: Episode) -> Episode:
    """The episode under the ``location`` convention (each Navigate to its GotoLocation destination)."""
    if episode.navigate_target == "location":
        return episode
    steps = tuple(replace(step, subgoal=SubGoal("Navigate", step.location)) if step.subgoal.action == "Navigate"
                  else step for step in episode.steps)
    return replace(episode, navigate_target="location", steps=steps)


def episodes_from_trajectory(traj: dict, name: str, split: str, navigate_target: str = "location",
                             unmapped: Counter | None = None) -> list[Episode]:
    """One episode per annotation of a trajectory; ``[]`` for a test file without a plan."""
    if navigate_target not in NAVIGATE_TARGETS:
        raise InvalidInput(f"navigate target must be one of {NAVIGATE_TARGETS}, got {navigate_target!r}")
    unmapped = Counter() if unmapped is None else unmapped
    raw = raw_steps(traj, name, unmapped)
    if raw is None:
        return []
    if navigate_target == "object":
        raw = navigate_to_object(raw)
    try:
        steps = tuple(Step(SubGoal(a, o, r), high_idx, image, location, target)
                      for a, o, r, high_idx, image, location, target in raw)
    except InvalidInput as error:
        raise InvalidInput(f"{name}: {error}") from None
    task_id = str(_field(traj, "task_id", name))
    trial = Path(name).parent.name or task_id
    anns = _field(traj, "turk_annotations.anns", name)
    scene = {key: value for key, value in traj.get("scene", {}).items() if key in SCENE_FIELDS}
    episodes = []
    for index, ann in enumerate(anns):
        instruction = _field(ann, "task_desc", name)
        if not isinstance(instruction, str):
            raise InvalidInput(f"{name}: field 'turk_annotations.anns.{index}.task_desc' is not text")
        episodes.append(Episode(
            episode_id=f"{trial}:{index}", task_id=task_id,
            task_type=str(_field(traj, "task_type", name)), split=split, annotation_index=index,
            instruction=instruction.strip(), floor_plan=str(traj.get("scene", {}).get("floor_plan", "")),
            navigate_target=navigate_target, steps=steps, pddl_params=dict(traj.get("pddl_params", {})),
            scene=scene,
            step_instructions=step_instructions_of(ann.get("high_descs", []),
                                                   f"{name}: field 'turk_annotations.anns.{index}.high_descs'"),
        ))
    return episodes


def load_episodes(source: str | Path, split: str, navigate_target: str = "location",
                  report: LoadReport | None = None) -> list[Episode]:
    """All episodes of a split; trajectories without a plan (test splits) are skipped and counted."""
    report = LoadReport() if report is None else report
    episodes: list[Episode] = []
    for name, traj in iter_raw_trajectories(source, split):
        report.trajectories += 1
        if "plan" not in traj:
            report.skipped_without_plan += 1
            continue
        episodes.extend(episodes_from_trajectory(traj, name, split, navigate_target, report.unmapped))
    return episodes


def spread_over_task_types(episodes: list[Episode], limit: int | None) -> list[Episode]:
    """``limit`` episodes taken in turn from each task type (different trajectories first); all if None."""
    if limit is None:
        return episodes
    if limit < 1:
        raise InvalidInput(f"--limit must be at least 1, got {limit}")
    by_type: dict[str, list[Episode]] = {}
    for episode in sorted(episodes, key=lambda e: (e.annotation_index, e.episode_id)):
        by_type.setdefault(episode.task_type, []).append(episode)
    order = [t for t in TASK_TYPES if t in by_type] + sorted(set(by_type) - set(TASK_TYPES))
    picked: list[Episode] = []
    depth = 0
    while len(picked) < min(limit, len(episodes)):
        for task_type in order:
            if depth < len(by_type[task_type]) and len(picked) < limit:
                picked.append(by_type[task_type][depth])
        depth += 1
    return picked
