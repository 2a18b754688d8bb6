"""The correct next sub-goal at a state that any planner reached closed loop, from the world and the expert plan.

``ExpertPath`` executes an episode's expert plan once, without failures, on a fresh ``Executor`` of the same
episode and seed (the same room), and keeps the world before each expert step (``world_key``: what lies where
with its heated / cooled / cleaned marks, the held object, what is open, on, sliced; not where the agent
stands) and the place the expert faced there. Navigates change no world, so the expert steps with one world
form a block: the Navigates that lead to an interaction (or to Stop), then that interaction. A world also
matches an expert world that differs from it only in what is open or closed among the receptacles the rest
of the plan never names, stands at or takes an object from (a cabinet a planner opened on a detour, a fridge
it left open): those change nothing the remaining plan needs, so the expert's path goes on from there.

``Oracle`` follows one closed-loop run. Its position is the block of the current world, searched forward from
the last one (a plan that puts an object back where it lay revisits a world; a planner that undoes a step goes
back, searched from the start). The label is the block's interaction where its preconditions hold now
(``Executor.check``) and the agent has navigated since the world became this one as often as the expert did in
the block (else the expert's next Navigate of the block: the expert's own step on its path, also where it
navigates to the place it stands at); where they fail, or where the agent does not stand where the expert did
for that interaction (another instance of the class may lie within reach elsewhere: picking it up would leave
the expert's path), the Navigate the expert plan took to the interaction (the last one before it). Stop once
the world is the final one. So a silent wrong navigation is answered with the same Navigate again, a dropped
object with its PickupObject again, as ``hapfi synth`` labels recoveries. Where the world matches no expert
step (a planner picked up or put down what the expert never did) the oracle cannot say: None.
"""

from __future__ import annotations

from dataclasses import dataclass

from hapfi_ros.alfred.executor import Executor
from hapfi_ros.alfred.goals import Changes, instances
from hapfi_ros.alfred.trajectories import Episode
from hapfi_ros.alfred.world import WorldState
from hapfi_ros.subgoal import SubGoal

#: The world of a state without the agent's place (``world_key``).
WorldKey = tuple


def world_key(state: WorldState, changes: Changes) -> WorldKey:
    """Every object with where it lies ("" in hand) and its marks, sorted, and the opened, on and sliced sets."""
    objects = sorted((name, where or "", tuple(sorted(marks))) for name, where, marks in instances(state, changes))
    return tuple(objects), frozenset(state.opened), frozenset(state.toggled_on), frozenset(state.sliced)


@dataclass(frozen=True)
class ExpertPath:
    """An episode's expert plan with the world (``world_key``) and the place before each of its steps."""

    plan: tuple[SubGoal, ...]
    worlds: tuple[WorldKey, ...]
    places: tuple[str, ...]

    @classmethod
    def of(cls, episode: Episode, seed: int = 0, scene_objects: dict[str, list[str]] | None = None,
           world: str | None = None) -> ExpertPath:
        """The expert plan of ``episode`` (its own Navigate convention) executed in the room of ``seed`` (its
        ``world``), with ALFRED's instance of each step (``Step.target``); a step refused there (a Navigate to
        where the expert stands) is left out of the path."""
        executor = Executor(episode, seed, 0.0, scene_objects, world=world)
        plan, worlds, places = [], [], []
        for step in episode.steps:
            world_before, place = world_key(executor.state, executor.changes), executor.state.place
            if step.subgoal.action != "Stop" and not executor.execute(step.subgoal, step.target).success:
                continue
            plan.append(step.subgoal)
            worlds.append(world_before)
            places.append(place)
        return cls(tuple(plan), tuple(worlds), tuple(places))

    def block(self, world: WorldKey, start: int) -> range | None:
        """The steps of the first block whose world is this one from step ``start`` on, else from the first
        step; failing both, the same for a block whose world differs only in what the rest of the plan needs
        not be open or closed (``matches``)."""
        for exact in (True, False):
            for begin in (start, 0):
                first = next((index for index in range(begin, len(self.plan))
                              if (self.worlds[index] == world if exact else self.matches(world, index))), None)
                if first is not None:
                    last = first
                    while last + 1 < len(self.plan) and self.worlds[last + 1] == self.worlds[first]:
                        last += 1
                    return range(first, last + 1)
        return None

    def matches(self, world: WorldKey, index: int) -> bool:
        """``world`` is the one before step ``index`` up to what is open or closed among receptacles that the
        plan from ``index`` on never names, stands at, or takes an object from."""
        objects, opened, toggled_on, sliced = world
        expert_objects, expert_opened, expert_toggled_on, expert_sliced = self.worlds[index]
        if (objects, toggled_on, sliced) != (expert_objects, expert_toggled_on, expert_sliced):
            return False
        needed = set(self.places[index:])
        for subgoal in self.plan[index:]:
            needed |= {subgoal.object, subgoal.receptacle}
        while (inside := {where for name, where, _ in objects if name in needed} - needed):
            needed |= inside  # the containers of what the plan takes, out to the fixed receptacle
        return not (opened ^ expert_opened) & needed

    def on_path(self, executor: Executor) -> bool:
        """The executor's world and place are those before some expert step (where the expert itself was)."""
        key, place = world_key(executor.state, executor.changes), executor.state.place
        return any(world == key and at == place for world, at in zip(self.worlds, self.places, strict=True))

    def navigate_before(self, index: int) -> SubGoal | None:
        """The expert's last Navigate before step ``index``."""
        return next((self.plan[k] for k in reversed(range(index)) if self.plan[k].action == "Navigate"), None)


class Oracle:
    """The labels of one closed-loop run: ``label(executor)`` before each of its steps (module docstring)."""

    def __init__(self, path: ExpertPath) -> None:
        self.path = path
        self.world: WorldKey | None = None
        self.steps: range | None = range(0, 1)
        #: The executor's Navigates executed when the world became the current one.
        self.navigations = 0

    def label(self, executor: Executor) -> SubGoal | None:
        """The correct next sub-goal in the executor's state; None where the oracle cannot say."""
        world = world_key(executor.state, executor.changes)
        if world != self.world:
            start = self.steps.start if self.steps is not None else 0
            self.world, self.steps = world, self.path.block(world, start)
            self.navigations = executor.executed["Navigate"]
        if self.steps is None:
            return None
        plan, last = self.path.plan, self.steps[-1]
        elsewhere = plan[last].action != "Stop" and executor.state.place != self.path.places[last]
        if elsewhere or executor.check(plan[last])[0]:
            return self.path.navigate_before(last)
        navigates = [index for index in self.steps[:-1] if plan[index].action == "Navigate"]
        done = executor.executed["Navigate"] - self.navigations
        return plan[navigates[done]] if done < len(navigates) else plan[last]
