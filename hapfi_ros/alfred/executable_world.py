"""The executor's world: ``world``'s model, with starting places in which the expert plan can be executed.

``world.WorldBuilder`` infers where things start from the plan and never checks a precondition, which is
all ``hapfi synth`` needs. An executor checks them (``executor``), so this builder infers a room in which
ALFRED's own plan meets every one, by general rules read off the plan and the task's goal:
- where ALFRED navigates to an object, it lies on the fixed receptacle that the plan then opens (before it
  touches the object) or puts something on (a surface) before it moves on; else where the plan picks one
  up later from a receptacle that it has put none on and that does not close; else on a surface of the
  floor plan that the plan does not take one to (``support_for``);
- fixed receptacles that the plan uses one after the other without navigating stand next to each other
  (``nearby``: a counter beside the sink), and addressing one of them by name (PutObject, OpenObject,
  CloseObject) turns the agent to it (``faces``);
- going to an object goes to one that the agent has not put down itself, and that no closed door hides,
  where there is one (``place_of``); where the plan goes on to pick up again an object of a class that it
  has only put down, to put it down there again, the room holds another one (two-object tasks), and where
  it goes on to slice one of which only pieces are left, another whole one (``locate``);
- a movable receptacle that the plan puts something into before any other use lies where that happens;
- what the plan closes, puts into or picks up from before it opens it was open from the start;
- what the goal needs and the plan never does held from the start (``goals.Goal.start_places``).
"""

from __future__ import annotations

import numpy as np

from hapfi_ros.alfred.trajectories import Episode
from hapfi_ros.alfred.world import (
    FIXTURES,
    OPENABLE,
    OPENS,
    STANDALONE,
    WorldBuilder,
    WorldState,
    is_fixed_receptacle,
    sliced_name,
)
from hapfi_ros.subgoal import SubGoal

#: Sub-goals that name a fixed receptacle the agent must face, and turn it to one that stands nearby.
ADDRESSING = ("PutObject", "OpenObject", "CloseObject")


def addressed(subgoal: SubGoal) -> str:
    """The receptacle a PutObject, OpenObject or CloseObject acts on."""
    return subgoal.receptacle if subgoal.action == "PutObject" else subgoal.object


def starts_open(episode: Episode) -> set[str]:
    """What the plan uses as open (closes, puts into, picks up from) before it opens it."""
    opened, seen = set(), set()
    for step in episode.steps:
        action = step.subgoal.action
        if action not in (*ADDRESSING, "PickupObject"):
            continue
        name = step.location if action == "PickupObject" else addressed(step.subgoal)
        if name in OPENS and name not in seen:
            seen.add(name)
            if action != "OpenObject":
                opened.add(name)
    return opened


class ExecutableWorldBuilder(WorldBuilder):
    """``WorldBuilder`` with the rules of the module docstring; ``given`` maps objects to where they lie from
    the start (``goals.Goal.start_places``)."""

    def __init__(self, episode: Episode, scene: list[str], rng: np.random.Generator,
                 given: dict[str, str] | None = None) -> None:
        super().__init__(episode, scene, rng)
        self.given = dict(given or {})
        #: Fixed receptacles standing next to each other (learnt in the probe).
        self.nearby: dict[str, set[str]] = {}
        #: (container, object) where the agent has put an object down and not taken one of them again.
        self.put_down: set[tuple[str, str]] = set()
        self.probing = True

    def prepare(self, probe: WorldState) -> None:
        for name, receptacle in self.given.items():
            self.spawn(probe, receptacle, name)

    def initially_open(self) -> set[str]:
        return starts_open(self.episode)

    def probed(self) -> None:
        super().probed()
        self.put_down = set()
        self.probing = False

    def _receptacle_at_hand(self, step_index: int, name: str) -> str | None:
        """The fixed receptacle the plan opens before it touches ``name``, or puts onto (a surface, not into a
        closed one), before it moves on."""
        used = False
        for later in self.episode.steps[step_index + 1:]:
            action, target, receptacle = later.subgoal.action, later.subgoal.object, later.subgoal.receptacle
            if action == "Navigate":
                break
            used = used or target in (name, sliced_name(name))
            if action == "OpenObject" and is_fixed_receptacle(target) and not used:
                return target
            if action == "PutObject" and is_fixed_receptacle(receptacle) and receptacle not in OPENABLE:
                return receptacle
        return None

    def support_for(self, step_index: int, name: str) -> str:
        """The receptacle at hand, else where the plan picks one (or a piece) up from a receptacle that it has
        put none on before and that does not close (an object gone to directly is not shut in), else a surface
        that the plan does not put one on (it does not start where the task takes it)."""
        at_hand = self._receptacle_at_hand(step_index, name)
        if at_hand is not None:
            return at_hand
        put_on = set()
        for later in self.episode.steps[step_index + 1:]:
            action, target = later.subgoal.action, later.subgoal.object
            if action == "PutObject" and target in (name, sliced_name(name)):
                put_on.add(later.subgoal.receptacle)
            if (action == "PickupObject" and target in (name, sliced_name(name))
                    and is_fixed_receptacle(later.location) and later.location not in put_on | set(OPENABLE)):
                return later.location
        return self.any_surface(put_on)

    def _puts_back(self, step_index: int, name: str, receptacle: str) -> bool:
        """The plan's next PutObject of ``name`` after ``step_index`` puts it on ``receptacle``."""
        put = next((later.subgoal for later in self.episode.steps[step_index + 1:]
                    if later.subgoal.action == "PutObject" and later.subgoal.object == name), None)
        return put is not None and put.receptacle == receptacle

    def _only_put_down(self, state: WorldState, name: str) -> bool:
        return all((container, name) in self.put_down for container, _ in state.resting_places(name))

    def place_of(self, state: WorldState, name: str) -> str | None:
        """The fixed receptacle where a ``name`` (else a piece of it) lies: first one the agent has not put down,
        then one no closed door hides; None where none lies anywhere (or only in hand)."""
        candidate = name if state.resting_places(name) else sliced_name(name)
        places = state.resting_places(candidate)

        def rank(place: tuple[str, str]) -> tuple[bool, bool]:
            container, top = place
            hidden = any(r in OPENABLE and r not in state.opened for r in (container, top))
            return (container, candidate) in self.put_down, hidden

        return min(places, key=rank)[1] if places else None

    def locate(self, state: WorldState, step_index: int, name: str) -> str | None:
        """``place_of``; in the probe None (so that one is spawned) where the plan goes on to slice a whole one
        and there is none, or fetches another (``_only_put_down`` and put back there)."""
        found = self.place_of(state, name)
        if found is None or not self.probing:
            return found
        uses = [later.subgoal for later in self.episode.steps[step_index + 1:]
                if later.subgoal.object in (name, sliced_name(name))]
        if uses and uses[0].action == "SliceObject" and not state.resting_places(name):
            return None
        fetches = (bool(uses) and uses[0].action == "PickupObject" and self._only_put_down(state, name)
                   and self._puts_back(step_index, name, found))
        return None if fetches else found

    def faces(self, state: WorldState, receptacle: str) -> bool:
        """``receptacle`` is the place in front or stands next to it."""
        return receptacle == state.place or receptacle in self.nearby.get(state.place, ())

    def in_reach(self, state: WorldState, name: str) -> str | None:
        """The receptacle a sub-goal naming ``name`` acts on: ``name`` where it ``faces``, else None."""
        return name if self.faces(state, name) else None

    def key(self, state: WorldState, name: str) -> str:
        """The ``contents`` / ``opened`` / ``toggled_on`` key of ``name``: the class itself (one per class)."""
        return name

    def destination(self, state: WorldState, name: str, target: str = "") -> str | None:
        """The place the agent faces once it has gone to ``name`` (one receptacle per class: ``target`` changes
        nothing); None where ``name`` is not in the room."""
        if is_fixed_receptacle(name) or name in STANDALONE:
            return name if name in state.contents or name in self.scene else None
        basins = [basin for basin, fixture in FIXTURES.items() if fixture == name and basin in state.contents]
        if basins:
            return basins[0]
        return self.place_of(state, name)

    def near(self, state: WorldState, name: str) -> str | None:
        """The container of one ``name`` at the place (``WorldState.at_place``)."""
        return state.at_place(name)

    def lies_hidden(self, state: WorldState, name: str) -> bool:
        """Never: ``destination`` goes behind closed doors too."""
        return False

    def apply(self, state: WorldState, step_index: int, subgoal: SubGoal) -> WorldState:
        action, name = subgoal.action, subgoal.object
        state = state.copy()
        receptacle = addressed(subgoal) if action in ADDRESSING else None
        if receptacle is not None and is_fixed_receptacle(receptacle) and receptacle != state.place:
            if self.probing and is_fixed_receptacle(state.place):
                self.nearby.setdefault(state.place, set()).add(receptacle)
                self.nearby.setdefault(receptacle, set()).add(state.place)
            if self.faces(state, receptacle):
                state.location = state.place = receptacle
        if action == "PickupObject":
            container = state.at_place(name)
            if (self.probing and container is not None and (container, name) in self.put_down
                    and self._puts_back(step_index, name, container)):
                self.spawn(state, container, name)  # another one lay there: the plan fetches a second
            self.put_down.discard((container, name))
        if (action == "PutObject" and self.probing and not is_fixed_receptacle(subgoal.receptacle)
                and state.held != subgoal.receptacle and not state.resting_places(subgoal.receptacle)):
            self.spawn(state, state.place, subgoal.receptacle)  # a movable receptacle lies where it is used
        after = super().apply(state, step_index, subgoal)
        if action == "PutObject":
            self.put_down.add((subgoal.receptacle, name))
        return after
