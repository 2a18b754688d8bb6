"""The episode's own ALFRED room: every object where ``scene.object_poses`` put it, in the floor plan's receptacles.

The receptacles are the instances of the floor plan's scene table (``scene_table``: the fixed receptacles and
standing lamps that the plans of all its trajectories name, with positions), keyed ``Class|x|y|z``; a fixed
receptacle class of the floor plan (``scene_objects.json``) that no plan names is one instance without a
position, keyed by its class. Objects are per class, as in ``world`` (movable receptacles too: two bowls share
one ``contents`` key).
- Every object of ``object_poses`` (classes of the vocabulary, no receptacles or fixtures), and every other
  object the table knows of the floor plan (desk lamps: ALFRED does not pose them), lies on the fixed
  receptacle of the nearest known pair (``pairs``: where an object at that spot was picked up from in some
  trajectory) within ``KNOWN_PAIR_M``, else of the nearest positioned instance by horizontal distance plus
  ``HEIGHT_WEIGHT`` times the height difference (96.4 % / 73.0 % right, leave one trajectory out). An object
  within ``IN_MOVABLE_M`` (horizontally) of a movable receptacle, from 2 cm below to 30 cm above it, lies in it
  (the nearest such; never a movable receptacle, whose contents are per class).
  Nothing else is added: the room holds the classes and counts that ALFRED placed.
- The objects the plan picks up where they lie from the start (``first_uses``: before the plan names them
  otherwise) lie where it picks them up (``plan_pairs``: the fixed receptacle instance its Navigate before
  goes to) before any other rule, and in a movable receptacle only where that Navigate names one (ALFRED's
  ``coordinateReceptacleObjectId``); where the goal's object must lie in its movable receptacle and the plan
  never puts it into one, the one nearest the movable receptacle the plan picks up lies in it
  (``in_movable_from_start``, ``goals.Goal.start_places``).
- Everything starts closed (AI2-THOR's scenes) but what the plan uses as open before it opens it
  (``open_from_start``) and what holds an object that the plan picks up, switches or slices where it lies
  without opening it first (``open_for_uses``: a ball on the floor or a lamp on a dresser, read as in the
  drawer nearest it); ``object_toggles`` entries that are on start on (every one in the data is off).
  ``dirty_and_empty`` makes objects dirty and containers empty in ALFRED, which changes no goal condition
  (cleaned is the faucet's mark, ``goals.Changes``, as ALFRED's environment records it), so it changes
  nothing here.
- What lies in a closed receptacle is not visible (``WorldState.visible_contents``) until it is opened.
- The agent starts at the positioned receptacle nearest ``init_action``.

Where the agent is: ``place`` is an instance. A sub-goal names a class; it acts on the place where that is of
the class, else on the nearest instance of the class within ``REACH_M`` (horizontally) of the place
(``in_reach``). A PickupObject takes from the place only (search); an object sliced or switched and a
movable receptacle put into (a pot on the burner beside the counter) may lie at the place or on a receptacle
within reach (``within_reach``, ``near``: one no closed door hides first, then one the agent put down
itself). A PickupObject with ALFRED's id takes that object where it was put when that is within reach, and
without one also what the agent put down itself within reach (``pickup_from``: the plan takes back what it
cleaned in the basin beside the counter without going there). ``Navigate X`` (``destination``):
- with an instance hint (``Step.target``, what ALFRED's next action acts on: the expert's replay and the
  oracle's path), the instance of the hint's class nearest the hint's position, or for an object's position
  the receptacle it lies on by the placement rule;
- else for a receptacle class, the nearest instance (from the place) not yet gone to, else the nearest other
  one (all searched: round again), else the place itself (a room with one); so ``Navigate Drawer`` again opens
  the search of the next drawer;
- for an object class (or its pieces), the receptacle where one lies, preferring one the agent did not put
  down itself, then one not gone to yet, then the nearest; never one behind a closed door (None: the executor
  refuses it as ``inside_closed``);
- a fixture (Faucet) as its basin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from hapfi_ros.alfred.executable_world import ADDRESSING, addressed, starts_open
from hapfi_ros.alfred.goals import Goal
from hapfi_ros.alfred.scene_table import canonical, id_position, is_place, load_scene_table
from hapfi_ros.alfred.trajectories import Episode, object_type
from hapfi_ros.alfred.world import (
    FIXTURES,
    OPENABLE,
    SLICE_PIECES,
    SLICEABLE,
    WorldBuilder,
    WorldState,
    class_of,
    is_fixed_receptacle,
    sliced_name,
)
from hapfi_ros.errors import InvalidInput
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import MOVABLE_RECEPTACLES, OBJECT_INDEX

#: A known pair this close (metres) to an object gives its receptacle.
KNOWN_PAIR_M = 0.3
#: Weight of the height difference against the horizontal distance in the nearest-receptacle rule.
HEIGHT_WEIGHT = 0.5
#: An object this close (horizontally) to a movable receptacle on the same receptacle lies in it.
IN_MOVABLE_M = 0.12
#: Receptacles this close (horizontally) to the place are within reach of the agent standing there.
REACH_M = 1.0
#: An object this close to where the plan picks one up is that one.
SAME_SPOT_M = 0.01
#: Sub-goals that reach an object where it lies (``open_for_uses``).
USES: tuple[str, ...] = ("PickupObject", "ToggleObjectOn", "ToggleObjectOff", "SliceObject")

Position = tuple[float, float, float]


def instance_key(name: str, position: Sequence[float]) -> str:
    return f"{name}|{position[0]:.2f}|{position[1]:.2f}|{position[2]:.2f}"


def identity(object_id: str, whole: bool = False) -> str:
    """An ALFRED id in one spelling (``instance_key``); ``whole``: a sliced piece's whole object."""
    name = object_id.split("|", 1)[0] if whole else object_type(object_id)
    return instance_key(name, id_position(object_id))


def has_scene(episode: Episode, table: dict[str, dict]) -> bool:
    """The episode carries its ALFRED scene and its floor plan is in the table (the scene world applies)."""
    return bool(episode.scene.get("object_poses")) and episode.floor_plan in table


#: The worlds an episode can be executed in (``executor``): its own room, or the one inferred from its plan.
WORLDS: tuple[str, ...] = ("scene", "plan")


def world_of(episode: Episode, world: str | None, table: dict[str, dict] | None = None) -> str:
    """The world an episode runs in: ``world``, or (None) ``scene`` where it carries its scene, else ``plan``."""
    if world is not None and world not in WORLDS:
        raise InvalidInput(f"unknown world {world!r}; expected one of {', '.join(WORLDS)}")
    if world == "plan" or (world is None and not episode.scene.get("object_poses")):
        return "plan"
    if not has_scene(episode, load_scene_table() if table is None else table):
        if world is None:
            return "plan"
        raise InvalidInput(f"episode {episode.episode_id} has no ALFRED scene of {episode.floor_plan} (its "
                           "object_poses, and the floor plan in the scene table): use the plan world")
    return "scene"


class SceneRoom:
    """One floor plan's receptacle instances and the placement rule (module docstring)."""

    def __init__(self, floor_plan: str, table: dict[str, dict], scene_classes: Sequence[str]) -> None:
        rows = table.get(floor_plan, {"receptacles": [], "objects": [], "pairs": []})
        self.positions: dict[str, Position | None] = {}
        keys = []
        for name, *position in rows["receptacles"]:
            key = instance_key(name, position)
            keys.append(key)
            self.positions[key] = tuple(position)
        for name in sorted(set(scene_classes)):
            if is_place(name) and not any(class_of(key) == name for key in self.positions):
                self.positions[name] = None
        self.pairs = [(name, (x, y, z), keys[index]) for name, x, y, z, index in rows["pairs"]]
        self.objects = [(name, (x, y, z)) for name, x, y, z in rows["objects"]]

    def receptacle_at(self, position: Sequence[float]) -> str | None:
        """The fixed receptacle an object at ``position`` lies on (module docstring)."""
        near = min(((math.dist(at, position), key) for _, at, key in self.pairs), default=None)
        if near is not None and near[0] < KNOWN_PAIR_M:
            return near[1]
        placed = [(math.hypot(at[0] - position[0], at[2] - position[2]) + HEIGHT_WEIGHT * abs(at[1] - position[1]),
                   key) for key, at in self.positions.items() if at is not None and is_fixed_receptacle(key)]
        return min(placed)[1] if placed else None

    def nearest(self, name: str, position: Sequence[float]) -> str | None:
        """The instance of class ``name`` nearest ``position``."""
        found = [(math.dist(at, position), key) for key, at in self.positions.items()
                 if at is not None and class_of(key) == name]
        return min(found)[1] if found else None

    def distance(self, a: str, b: str) -> float:
        """Horizontal distance of two instances (infinite where one has no position)."""
        pa, pb = self.positions.get(a), self.positions.get(b)
        return math.inf if pa is None or pb is None else math.hypot(pa[0] - pb[0], pa[2] - pb[2])


def pose_position(pose: dict) -> Position:
    at = pose["position"]
    return float(at["x"]), float(at["y"]), float(at["z"])


class SceneWorldBuilder(WorldBuilder):
    """The episode's room (module docstring); ``apply`` steps it, ``destination`` and ``in_reach`` say where."""

    def __init__(self, episode: Episode, room: SceneRoom, rng: np.random.Generator) -> None:
        super().__init__(episode, sorted({class_of(key) for key in room.positions}), rng)
        self.room = room
        #: Instances the agent has gone to (Navigate), and (container, object) that it put down itself.
        self.searched: set[str] = set()
        self.put_down: set[tuple[str, str]] = set()
        #: Where the objects that a caller named by ALFRED id (``track``) were put, and the one in hand.
        self.moved: dict[str, str] = {}
        self.holding = ""

    def initial_state(self) -> WorldState:
        """The room at the start of the episode (module docstring)."""
        room = self.room
        contents: dict[str, list[str]] = {key: [] for key in room.positions}
        placed: list[tuple[str, Position, str]] = []
        posed = [(canonical(pose["objectName"].split("_")[0]), pose_position(pose))
                 for pose in self.episode.scene.get("object_poses", [])]
        own = self.plan_pairs()
        for name, position in [*posed, *room.objects]:
            if name is None or name not in OBJECT_INDEX or is_place(name) or name in FIXTURES.values():
                continue
            receptacle = next((key for at, key in own if key is not None and math.dist(at, position) < SAME_SPOT_M),
                              None)
            receptacle = receptacle or room.receptacle_at(position)
            if receptacle is not None:
                placed.append((name, position, receptacle))
        located: list[tuple[str, Position, str]] = []
        for name, position, receptacle in placed:
            holders = [(math.hypot(at[0] - position[0], at[2] - position[2]), other) for other, at, _ in placed
                       if other in MOVABLE_RECEPTACLES and name not in MOVABLE_RECEPTACLES
                       and 0 <= position[1] - at[1] + 0.02 < 0.3]
            near = min(holders, default=None)
            loose = any(math.dist(at, position) < SAME_SPOT_M for at, _ in own)
            located.append((name, position, near[1] if near is not None and near[0] < IN_MOVABLE_M and not loose
                            else receptacle))
        located = self.in_movable_from_start(located)
        for name, _, container in located:
            contents.setdefault(container, []).append(name)
        on = {canonical(toggle["objectType"]) for toggle in self.episode.scene.get("object_toggles", [])
              if toggle.get("isOn")}
        toggled = {key for key in contents if class_of(key) in on} | {name for name in on if name is not None}
        start = self.start_place(contents)
        self.searched = {start}
        return WorldState(start, start, contents=contents, opened=self.open_from_start() | self.open_for_uses(
            located), toggled_on=toggled)

    def first_uses(self, actions: Sequence[str] = ("PickupObject",)) -> list[tuple[int, str]]:
        """(step index, ALFRED id) of each sub-goal of ``actions`` on an object that the plan has not named
        before (an earlier use, a Navigate to it for anything but using it: to put something into it): the
        object lies where it lies from the start."""
        found, named = [], set()
        steps = self.episode.steps
        for index, step in enumerate(steps):
            if not step.target:
                continue
            if step.subgoal.action == "Navigate" and not is_place(canonical(object_type(step.target)) or ""):
                after = steps[index + 1] if index + 1 < len(steps) else None
                if after is None or after.subgoal.action not in actions or identity(after.target) != identity(
                        step.target):
                    named.add(identity(step.target))
            elif step.subgoal.action in actions and identity(step.target) not in named:
                named.add(identity(step.target))
                found.append((index, step.target))
        return found

    def in_movable_from_start(self, located: list[tuple[str, Position, str]]) -> list[tuple[str, Position, str]]:
        """``located`` with the goal's object in its movable receptacle where the plan never puts it into one
        (``goals.Goal.start_places``; scenes in which part of the goal already holds): the one nearest the
        movable receptacle that the plan picks up, unless one lies in it already."""
        goal = Goal.from_episode(self.episode)
        whole, movable = goal.task.object_target, goal.task.mrecep_target
        if goal.start_places(self.episode).get(goal.object_target) != movable or any(
                name == whole and container == movable for name, _, container in located):
            return located
        picked = [id_position(target) for _, target in self.first_uses()
                  if canonical(object_type(target)) == movable]
        candidates = [(math.dist(position, picked[0]), index) for index, (name, position, _) in enumerate(located)
                      if name == whole] if picked else []
        if not candidates:
            return located
        index = min(candidates)[1]
        return [(name, position, movable if at == index else container)
                for at, (name, position, container) in enumerate(located)]

    def open_for_uses(self, located: list[tuple[str, Position, str]]) -> set[str]:
        """The openable receptacle in which an object lies that the plan picks up, switches or slices where it
        lies from the start (``first_uses``) without opening one of that class between its Navigate and that
        step: ALFRED reaches it there, so it is not shut in (mostly an object on the floor or on top of a
        dresser, read as in the nearest drawer)."""
        opened, opened_here = set(), set()
        uses = dict(self.first_uses(USES))
        for index, step in enumerate(self.episode.steps):
            action = step.subgoal.action
            if action == "Navigate":
                opened_here = set()
            elif action == "OpenObject":
                opened_here.add(step.subgoal.object)
            elif index in uses:
                target = uses[index]
                name, position = canonical(object_type(target)), id_position(target)
                container = next((container for other, at, container in located
                                  if other == name and math.dist(at, position) < SAME_SPOT_M), None)
                if container is not None and class_of(container) in OPENABLE and class_of(
                        container) not in opened_here:
                    opened.add(container)
        return opened

    def plan_pairs(self) -> list[tuple[Position, str | None]]:
        """(position, receptacle) of each object the plan picks up where it lies from the start (``first_uses``)
        unless its Navigate before names a movable receptacle (ALFRED's ``coordinateReceptacleObjectId``: it
        lies in that): the instance that Navigate went to (``hinted``) where it is a fixed receptacle, else
        None (it went to the object itself)."""
        pairs: list[tuple[Position, str | None]] = []
        for index, target in self.first_uses():
            navigate = next((step for step in reversed(self.episode.steps[:index])
                             if step.subgoal.action == "Navigate"), None)
            if navigate is not None and canonical(object_type(navigate.target or "")) in MOVABLE_RECEPTACLES:
                continue
            at = self.hinted(navigate.target) if navigate is not None and navigate.target else None
            pairs.append((id_position(target), at if at is not None and is_fixed_receptacle(at) else None))
        return pairs

    def open_from_start(self) -> set[str]:
        """What the plan uses as open before it opens it (``executable_world.starts_open``), as the instance
        where it first does (of the class, nearest the instance its Navigate before went to)."""
        opened, at = set(), None
        classes = starts_open(self.episode)
        for step in self.episode.steps:
            action = step.subgoal.action
            if action == "Navigate":
                at = self.hinted(step.target) if step.target else None
                continue
            name = step.location if action == "PickupObject" else addressed(step.subgoal)
            if action not in (*ADDRESSING, "PickupObject") or name not in classes:
                continue
            classes = classes - {name}
            if not is_place(name):
                opened.add(name)
            elif at is not None and class_of(at) == name:
                opened.add(at)
            else:
                position = self.room.positions.get(at) if at is not None else None
                near = self.room.nearest(name, position) if position is not None else None
                opened.add(near or next(key for key in self.room.positions if class_of(key) == name))
        return opened

    def start_place(self, contents: dict[str, list[str]]) -> str:
        init = self.episode.scene.get("init_action", {})
        x, z = float(init.get("x", 0.0)), float(init.get("z", 0.0))
        positioned = [(math.hypot(at[0] - x, at[2] - z), key) for key, at in self.room.positions.items()
                      if at is not None]
        return min(positioned)[1] if positioned else sorted(contents)[0]

    def in_reach(self, state: WorldState, name: str) -> str | None:
        """The receptacle instance a sub-goal naming ``name`` (a class or an instance) acts on: the place where
        it is one, else the nearest within ``REACH_M`` of it; None where none is."""
        if name == state.place or class_of(state.place) == name:
            return state.place
        found = [(self.room.distance(state.place, key), key) for key in state.contents
                 if (key == name or ("|" not in name and class_of(key) == name))]
        near = [item for item in found if item[0] <= REACH_M]
        return min(near)[1] if near else None

    def within_reach(self, state: WorldState) -> list[str]:
        """The place and the fixed receptacles within ``REACH_M`` of it, nearest first."""
        near = sorted((self.room.distance(state.place, key), key) for key in state.contents
                      if key != state.place and is_fixed_receptacle(key))
        return [state.place, *(key for distance, key in near if distance <= REACH_M)]

    def near(self, state: WorldState, name: str) -> str | None:
        """The container of one ``name`` lying at the place or on a receptacle within reach, directly or in a
        movable receptacle there: one that no closed door hides first, then one that the agent put down itself
        (what a plan slices is what it has just set down), then the nearest."""
        found = []
        for place in self.within_reach(state):
            stack = [place]
            while stack:
                container = stack.pop()
                objects = state.contents.get(container, [])
                if name in objects:
                    found.append((self._hidden(state, container, place), (container, name) not in self.put_down,
                                  len(found), container))
                stack.extend(other for other in objects if other in state.contents)
        return min(found)[-1] if found else None

    def pickup_from(self, state: WorldState, name: str, target: str = "") -> tuple[str, str] | None:
        """(container, the place or receptacle within reach where it lies) that a PickupObject of ``name`` takes
        from: with ALFRED's id (``target``) where that object was put (``track``) when that is within reach;
        else one lying at the place; else one that the agent put down itself on a receptacle within reach (a
        plan takes back what it cleaned in the basin beside the counter without going there); None where none is."""
        reach = self.within_reach(state)
        where = self.moved.get(identity(target)) if target else None
        if where in reach and (found := state.at_place(name, where)) is not None:
            return found, where
        found = state.at_place(name)
        if found is not None:
            return found, state.place
        return next(((found, place) for place in reach[1:] if (found := state.at_place(name, place)) is not None
                     and (found, name) in self.put_down), None)

    def faces(self, state: WorldState, receptacle: str) -> bool:
        return self.in_reach(state, receptacle) is not None

    def key(self, state: WorldState, name: str) -> str:
        """The ``contents`` / ``opened`` / ``toggled_on`` key that a sub-goal naming ``name`` acts on."""
        return self.in_reach(state, name) or name

    def track(self, state: WorldState, subgoal: SubGoal, target: str) -> None:
        """A PickupObject or PutObject of the object with ALFRED id ``target`` was done: remember where it went."""
        if subgoal.action == "PickupObject":
            self.holding = target
        elif subgoal.action == "PutObject" and self.holding:
            key = self.in_reach(state, subgoal.receptacle)
            if key is None:  # into a movable receptacle: the fixed one it lies on
                container = self.near(state, subgoal.receptacle)
                key = container if container is None or is_fixed_receptacle(container) else state.top_container(
                    container)
            if key is not None:
                self.moved[identity(self.holding)] = key
            self.holding = ""

    def hinted(self, target: str) -> str | None:
        """The instance an ALFRED id (``Step.target``) names: of its class nearest its position; for an object
        the fixed receptacle where it was put (``track``; a piece: where its whole was), else where it lies from
        the start (the placement rule)."""
        name = canonical(object_type(target))
        try:
            position = id_position(target)
        except InvalidInput:
            return None
        if name is not None and is_place(name):
            return self.room.nearest(name, position)
        where = self.moved.get(identity(target)) or self.moved.get(identity(target, whole=True))
        return where or self.room.receptacle_at(position)

    def _hidden(self, state: WorldState, container: str, top: str) -> bool:
        return any(class_of(key) in OPENABLE and key not in state.opened for key in (container, top))

    def destination(self, state: WorldState, name: str, target: str = "") -> str | None:
        """Where ``Navigate name`` takes the agent (module docstring); None where no such place can be reached."""
        basin = next((basin for basin, fixture in FIXTURES.items() if fixture == name), None)
        if basin is not None and any(class_of(key) == basin for key in state.contents):
            name = basin
        hint = self.hinted(target) if target else None
        if hint is not None and hint in state.contents:
            return hint
        if is_place(name):
            instances = [key for key in state.contents if class_of(key) == name]
            if not instances:
                return None
            others = [key for key in instances if key != state.place]
            fresh = [key for key in others if key not in self.searched]
            candidates = fresh or others or instances
            return min(candidates, key=lambda key: (self.room.distance(state.place, key), key))
        candidate = name if state.resting_places(name) else sliced_name(name)
        places = [(container, top) for container, top in state.resting_places(candidate)
                  if not self._hidden(state, container, top)]
        if not places:
            return None
        return min(places, key=lambda place: ((place[0], candidate) in self.put_down, place[1] in self.searched,
                                              self.room.distance(state.place, place[1]), place[1]))[1]

    def lies_hidden(self, state: WorldState, name: str) -> bool:
        """Some ``name`` (or a piece) lies in the room, only behind closed doors."""
        return any(self._hidden(state, container, top) for candidate in (name, sliced_name(name))
                   for container, top in state.resting_places(candidate))

    def arrive(self, state: WorldState, step_index: int, location: str) -> None:
        target = self.episode.steps[step_index].target if step_index < len(self.episode.steps) else ""
        place = self.destination(state, location, target)
        if place is not None:
            state.location, state.place = location, place
            self.arrived(place)

    def arrived(self, place: str) -> None:
        """The agent went to ``place``: it has been searched."""
        self.searched.add(place)

    def apply(self, state: WorldState, step_index: int, subgoal: SubGoal, target: str = "") -> WorldState:
        """The state once ``subgoal`` has been done (its preconditions are the executor's); ``target``: the ALFRED
        id of its object, where the caller knows it (``track``)."""
        action, name, receptacle = subgoal.action, subgoal.object, subgoal.receptacle
        taken = self.pickup_from(state, name, target) if action == "PickupObject" else None
        if target:
            self.track(state, subgoal, target)
        state = state.copy()
        if action == "Navigate":
            self.arrive(state, step_index, name)
        elif action == "PickupObject":
            if taken is not None:
                state.contents[taken[0]].remove(name)
                self.put_down.discard((taken[0], name))
            state.held = name
        elif action == "PutObject":
            key = self.key(state, receptacle)
            if state.held == name:
                state.held = None
            state.contents.setdefault(key, []).append(name)
            self.put_down.add((key, name))
        elif action == "OpenObject":
            state.opened.add(self.key(state, name))
        elif action == "CloseObject":
            state.opened.discard(self.key(state, name))
        elif action == "ToggleObjectOn":
            state.toggled_on.add(self.key(state, name))
        elif action == "ToggleObjectOff":
            state.toggled_on.discard(self.key(state, name))
        elif action == "SliceObject":
            state.sliced.add(name)
            container = self.near(state, name) if name in SLICEABLE and state.held != name else None
            if container is not None:
                objects = state.contents[container]
                index = objects.index(name)
                objects[index:index + 1] = [sliced_name(name)] * SLICE_PIECES
        return state
