"""ALFRED's task goals, read from a trajectory's ``task_type`` and ``pddl_params``, checked on a world state.

The conditions are ALFRED's own (``env/tasks.py``, ``goal_conditions_met`` of each task class): a task is
done when every condition holds, and its goal-condition ratio is the share that hold.

| task type | conditions |
|---|---|
| pick_and_place_simple | the object in/on the parent receptacle |
| pick_two_obj_and_place | two of them in/on one parent receptacle (each counts) |
| look_at_obj_in_light | the object in hand; a lamp of the toggle target's class on and in view |
| pick_clean_then_place_in_recep | the object in the parent; an object cleaned; the same one both |
| pick_heat_then_place_in_recep | the object in the parent; an object heated; the same one both |
| pick_cool_then_place_in_recep | the object in the parent; an object cooled; the same one both |
| pick_and_place_with_movable_recep | the object in the movable receptacle; that in the parent; both at once |

A sliced target (``object_sliced``) adds "a piece exists" (two pieces for two objects). Names match as
ALFRED matches them, by substring of the object id (``get_objects_with_name_and_prop``): a target ``Apple``
is also met by its slices, ``Knife`` by a ButterKnife, ``Sink`` by a SinkBasin. Heated, cooled and cleaned
are marks on each object (``Changes``), set as ALFRED's environment sets them: what lies in the microwave
when it is switched on, in the fridge when it is closed, in the basin when its faucet is switched on.
The plan's world has one receptacle per class (``world``), so there "two in one receptacle" counts all
cabinets as one; the episode's own room (``scene_world``) has one per instance. In view means the lamp is
the place the agent faces or stands on it.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from hapfi_ros.alfred.trajectories import Episode
from hapfi_ros.alfred.world import FIXTURES, STANDALONE, WorldState, class_of, is_fixed_receptacle
from hapfi_ros.errors import InvalidInput
from hapfi_ros.vocab import CANONICAL_NAME, EMPTY, RECEPTACLE_INDEX, TASK_TYPES

SLICED = "Sliced"
HEATED, COOLED, CLEANED = "heated", "cooled", "cleaned"
#: The change each of the three change tasks needs.
CHANGE_OF_TASK: dict[str, str] = {"pick_clean_then_place_in_recep": CLEANED, "pick_heat_then_place_in_recep": HEATED,
                                  "pick_cool_then_place_in_recep": COOLED}


@dataclass(frozen=True)
class TaskArguments:
    """ALFRED's task arguments: the task type and its targets (``empty`` where none), what a goal and FILM's
    templates (``training.baselines``) take."""

    task_type: str
    object_target: str
    parent_target: str = EMPTY
    mrecep_target: str = EMPTY
    sliced: bool = False

    def __post_init__(self) -> None:
        if self.task_type not in TASK_TYPES:
            raise InvalidInput(f"unknown task type {self.task_type!r}; expected one of {TASK_TYPES}")

    @classmethod
    def from_pddl_params(cls, task_type: str, params: dict[str, Any]) -> TaskArguments:
        """ALFRED's ground truth (``traj_data.json`` ``pddl_params``) as template arguments."""

        def name(key: str) -> str:
            value = str(params.get(key) or "")
            return CANONICAL_NAME.get(value.lower(), value) if value else EMPTY

        return cls(task_type, name("object_target"), name("parent_target"), name("mrecep_target"),
                   bool(params.get("object_sliced", False)))


@dataclass
class Changes:
    """What ALFRED's environment records of each object beside the scene: heated, cooled, cleaned.

    ``marks[receptacle][i]`` is what happened to ``state.contents[receptacle][i]`` and ``held`` to the object
    in hand; the executor keeps them aligned with the world state as objects move and are sliced.
    """

    marks: dict[str, list[set[str]]] = field(default_factory=dict)
    held: set[str] = field(default_factory=set)

    def of(self, state: WorldState, receptacle: str) -> list[set[str]]:
        """The marks of what lies on or in ``receptacle``, one per object (objects never marked: empty)."""
        marks = self.marks.setdefault(receptacle, [])
        marks.extend(set() for _ in range(len(state.contents.get(receptacle, [])) - len(marks)))
        return marks


def is_pickupable(name: str) -> bool:
    """An object the agent can carry (not a fixed receptacle, a standing lamp or a fixture)."""
    name = class_of(name)
    return not is_fixed_receptacle(name) and name not in STANDALONE and name not in FIXTURES.values()


def is_receptacle(name: str) -> bool:
    """A receptacle class or instance (``world.class_of``)."""
    return class_of(name) in RECEPTACLE_INDEX and class_of(name) != EMPTY


def instances(state: WorldState, changes: Changes) -> list[tuple[str, str | None, set[str]]]:
    """Every object of the world: (name, the receptacle it lies on or in or None when in hand, its marks)."""
    found = [(name, receptacle, marks) for receptacle, names in state.contents.items()
             for name, marks in zip(names, changes.of(state, receptacle), strict=True)]
    return found + ([(state.held, None, changes.held)] if state.held is not None else [])


@dataclass(frozen=True)
class Goal:
    """One task's goal: ALFRED's task arguments (``TaskArguments``, what FILM's templates take too)
    and the lamp of a look-at task."""

    task: TaskArguments
    toggle_target: str = EMPTY

    def __post_init__(self) -> None:
        if self.task.object_target == EMPTY:
            raise InvalidInput(f"a {self.task.task_type} goal needs pddl_params.object_target")

    @classmethod
    def from_pddl_params(cls, task_type: str, params: dict[str, Any]) -> Goal:
        """The goal of a task type and its ``pddl_params`` (as ALFRED's ``get_targets``)."""
        toggle = str(params.get("toggle_target") or "")
        return cls(TaskArguments.from_pddl_params(task_type, params),
                   CANONICAL_NAME.get(toggle.lower(), toggle) if toggle else EMPTY)

    @classmethod
    def from_episode(cls, episode: Episode) -> Goal:
        """The goal of ``episode`` from its task type and ``pddl_params``."""
        return cls.from_pddl_params(episode.task_type, episode.pddl_params)

    @property
    def object_target(self) -> str:
        """The object as ALFRED's goal names it: ``Sliced`` appended for a sliced task."""
        return self.task.object_target + (SLICED if self.task.sliced else "")

    def start_places(self, episode: Episode) -> dict[str, str]:
        """Where the goal's object lies from the start because ALFRED's plan never takes it there (scenes in
        which part of the goal already holds): in the movable receptacle where the plan never puts it into
        one, on the parent receptacle where the plan never picks it (or a piece of it) up."""
        whole, parent, mrecep = self.task.object_target, self.task.parent_target, self.task.mrecep_target
        subgoals = episode.subgoals
        if self.task.task_type == "pick_and_place_with_movable_recep" and not any(
                g.action == "PutObject" and whole in g.object and mrecep in g.receptacle for g in subgoals):
            return {self.object_target: mrecep}
        if parent != EMPTY and not any(g.action == "PickupObject" and whole in g.object for g in subgoals):
            return {whole: parent}
        return {}

    def conditions(self, state: WorldState, changes: Changes) -> tuple[int, int]:
        """(conditions met, conditions) in ``state``; the task is done when both are equal."""
        everything = instances(state, changes)
        target, task = self.object_target, self.task.task_type
        objects = [(name, where, marks) for name, where, marks in everything if target in name and is_pickupable(name)]
        parents = {name for name in state.contents if self.task.parent_target in name and is_receptacle(name)}
        in_parent = [marks for _, where, marks in objects if where in parents]
        met = total = 0
        if self.task.sliced:
            total = 2 if task == "pick_two_obj_and_place" else 1
            met = min(sum(SLICED in name for name, _, _ in objects), total)
        if task == "pick_and_place_simple":
            return met + bool(in_parent), total + 1
        if task == "pick_two_obj_and_place":
            most = max(Counter(where for _, where, _ in objects if where in parents).values(), default=0)
            return met + min(most, 2), total + 2
        if task == "look_at_obj_in_light":
            lamps = [name for name in (*state.contents, *(name for name, _, _ in everything))
                     if self.toggle_target in name and name in state.toggled_on
                     and (name == state.place or state.at_place(name) is not None)]
            holding = any(where is None for _, where, _ in objects)
            return met + bool(lamps) + holding, total + 2
        if task == "pick_and_place_with_movable_recep":
            movables = {name for name, _, _ in everything if self.task.mrecep_target in name and is_pickupable(name)}
            in_movable = {where for _, where, _ in objects if where in movables}
            placed = {name for name, where, _ in everything if name in movables and where in parents}
            return met + bool(in_movable) + bool(placed) + bool(in_movable & placed), total + 3
        change = CHANGE_OF_TASK[task]
        return (met + bool(in_parent) + any(change in marks for _, _, marks in objects)
                + any(change in marks for marks in in_parent), total + 3)
