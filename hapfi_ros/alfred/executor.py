"""A symbolic ALFRED executor: any sub-goal applied to the simulated world, one step at a time, closed loop.

Two worlds (``world``, ``scene_world.WORLDS``): ``scene``, the episode's own room as ALFRED set it
(``scene_world``: every object of its ``scene.object_poses`` on or in its receptacle instance; the default
where the episode carries its scene), and ``plan``, ``hapfi synth``'s world model (``world``) with starting
places inferred so that ALFRED's own plan can be executed (``executable_world``; the default for episodes
without their scene, such as older bags), from the trajectory under the ``location`` convention and the
random stream of ``hapfi synth`` (``synth.episode_rng``): a seed gives every planner, under either Navigate
convention, the same room and the same failures. Frames are drawn by synth's renderer with its detector
noise. Effects are the world model's own (``WorldBuilder.apply``); the executor adds ALFRED's
preconditions. A sub-goal whose precondition fails changes nothing and reports success false with its reason,
a word of ``refusals.REFUSALS`` (and the words for a reader, ``Result.detail``):
- Navigate X: X is a receptacle of the room (or a standing lamp of the floor plan), the fixture of one
  (Faucet: its basin), or an object of the room, and the agent goes to where X lies (``location`` and
  ``object`` conventions alike; which instance: ``scene_world.SceneWorldBuilder.destination``, with the
  instance ALFRED's plan names where the caller passes it, ``execute(subgoal, target)``); with X (or a piece
  of it) in hand it is refused (``already_holding``), where X lies only behind closed doors in the scene world
  ``inside_closed``;
- PickupObject X: the hand is empty, X can be carried and lies at the current place (in the scene world
  also where the agent put it down within reach: ``SceneWorldBuilder.pickup_from``), not behind a closed door;
- PutObject X R: X is in hand, R is in front (the place, a receptacle next to it, or a movable receptacle
  lying at it) and open if it opens;
- OpenObject / CloseObject X: X opens (ALFRED's openable classes and the laptop) and is in front (as for R);
- ToggleObjectOn / ToggleObjectOff X: X switches (lamps, faucets, the microwave) and is in front (a faucet:
  its basin in front);
- SliceObject X: a knife (Knife or ButterKnife) in hand, X sliceable and in front;
- Stop ends the episode (``EpisodeRun``).
A sub-goal that would change nothing is refused, so that a no-op never counts as progress (a planner clears
its refusals on a success): a Navigate to the place the agent stands at (``already_there``), an Open of what
is open, a Close of what is closed, switching on what is on or off what is off (``already_open``,
``already_closed``, ``already_on``, ``already_off``).
Besides the scene it records what ALFRED's environment records for the goal (``goals.Changes``): what lies
in the microwave when it is switched on is heated, in the basin when its faucet is switched on cleaned, in
the fridge when it is closed cooled.

Injected failures: ``failure_rate`` is ``hapfi synth``'s (the share of episodes with failures, one or two
each, drawn by ``synth.plan_failures`` on the expert plan). A failure drawn at the k-th Navigate (or
PickupObject) that the expert's replay executes strikes the k-th Navigate (PickupObject) that any planner
executes with its preconditions met, retries included, so it depends on (seed, episode) only; one drawn on
a step the world refuses (a Navigate to where the expert stands) strikes the next executed one
(``planned_failures``). Both are silent (reported as
success, as a robot that cannot tell would): a wrong navigation ends in front of another receptacle of the
room (drawn from (seed, episode, failure)); a dropped object stays where it lay.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hapfi_ros.alfred.executable_world import ExecutableWorldBuilder
from hapfi_ros.alfred.goals import CLEANED, COOLED, HEATED, Changes, Goal, is_pickupable
from hapfi_ros.alfred.render import RENDER_VERSION, stable_hash
from hapfi_ros.alfred.scene_table import load_scene_table
from hapfi_ros.alfred.scene_world import SceneRoom, SceneWorldBuilder, world_of
from hapfi_ros.alfred.synth import (
    DROP,
    WRONG_NAVIGATION,
    Appearance,
    FrameRenderer,
    episode_rng,
    load_scene_objects,
    plan_failures,
    step_stamp,
    wrong_place,
)
from hapfi_ros.alfred.trajectories import Episode, with_location_targets
from hapfi_ros.alfred.world import (
    FIXTURES,
    OPENS,
    SLICE_PIECES,
    SLICEABLE,
    class_of,
    initial_world,
    is_fixed_receptacle,
    sliced_name,
)
from hapfi_ros.errors import InvalidInput
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import EMPTY, OPENABLE

KNIVES: tuple[str, ...] = ("Knife", "ButterKnife")
#: What switches on and off in ALFRED's plans.
TOGGLEABLE: tuple[str, ...] = ("DeskLamp", "FloorLamp", "Faucet", "Microwave")
@dataclass(frozen=True)
class Failure:
    """An injected failure: the ``ordinal``-th executed sub-goal of ``action`` (1-based) fails as ``kind``."""

    kind: str
    action: str
    ordinal: int


def planned_failures(plan: Episode, failures: dict[int, str], executed: Sequence[bool] | None = None) -> list[Failure]:
    """``synth.plan_failures``' plan steps as the ordinal of their action among the plan's sub-goals that the
    expert executes (``executed``, one per step: False where the world refuses it, such as a Navigate to where
    the expert stands; default all). A failure drawn on a refused step strikes the next executed step of its
    action (else the one before), one failure per step."""
    executed = [True] * len(plan.steps) if executed is None else list(executed)
    planned: list[Failure] = []
    for index, kind in sorted(failures.items()):
        action = plan.steps[index].subgoal.action
        ordinals = list(range(1, sum(done and step.subgoal.action == action
                                     for step, done in zip(plan.steps, executed, strict=True)) + 1))
        free = [ordinal for ordinal in ordinals if not any(f.action == action and f.ordinal == ordinal
                                                           for f in planned)]
        before = sum(done and step.subgoal.action == action
                     for step, done in zip(plan.steps[:index], executed[:index], strict=True))
        later = [ordinal for ordinal in free if ordinal > before]
        if free:
            planned.append(Failure(kind, action, later[0] if later else free[-1]))
    return planned


def expert_executes(plan: Episode, seed: int, scene: list[str], world: str | None) -> list[bool]:
    """Per step of ``plan`` (the ``location`` convention), whether the expert's replay executes it without
    failures (False: refused, such as a Navigate to where it stands); Stop counts as executed."""
    executor = Executor(plan, seed, 0.0, {plan.floor_plan: scene}, size=16, world=world)
    return [step.subgoal.action == "Stop" or executor.execute(step.subgoal, step.target).success
            for step in plan.steps]


def default_step_limit(episode: Episode) -> int:
    """Twice the expert plan (Stop included) plus 5 sub-goals."""
    return 2 * len(episode.steps) + 5


@dataclass
class Result:
    """What executing one sub-goal did: ``success`` as reported, why a precondition failed (a word of
    ``refusals.REFUSALS`` and the words for a reader), the failure injected."""

    success: bool
    reason: str = ""
    detail: str = ""
    failure: dict | None = None


class Executor:
    """The world of one episode at one seed; ``execute`` applies sub-goals, ``render`` draws the current state."""

    def __init__(self, episode: Episode, seed: int = 0, failure_rate: float = 0.0,
                 scene_objects: dict[str, list[str]] | None = None, size: int = 300,
                 appearance: Appearance | None = None, world: str | None = None) -> None:
        plan = with_location_targets(episode)
        self.seed = seed
        self.episode_id = episode.episode_id
        self.scene = (load_scene_objects() if scene_objects is None else scene_objects).get(episode.floor_plan, [])
        self.rng = episode_rng(plan, seed)
        self.world = world_of(plan, world)
        self.builder: ExecutableWorldBuilder | SceneWorldBuilder
        if self.world == "scene":
            self.builder = SceneWorldBuilder(plan, SceneRoom(plan.floor_plan, load_scene_table(), self.scene), self.rng)
            self.state = self.builder.initial_state()
        else:
            self.builder = ExecutableWorldBuilder(plan, self.scene, self.rng,
                                                  Goal.from_episode(plan).start_places(plan))
            self.state, _ = initial_world(plan, self.scene, self.rng, self.builder)
        self.renderer = FrameRenderer.for_episode(plan, seed, size, self.state.class_view().receptacles, self.scene,
                                                  appearance)
        drawn = plan_failures(plan, self.rng, failure_rate, self.state.receptacles)
        self.failures = planned_failures(plan, drawn, expert_executes(plan, seed, self.scene, world)) if drawn else []
        self.changes = Changes()
        self.executed: Counter[str] = Counter()

    def render(self, stamp_ns: int) -> tuple[np.ndarray, dict]:
        """The frame of the current state and its detections message, with detector noise."""
        image, detections, _ = self.renderer.render(self.state.class_view(), stamp_ns, self.rng)
        return image, detections

    def _open(self, key: str) -> bool:
        return class_of(key) not in OPENABLE or key in self.state.opened

    def _at_hand(self, name: str) -> bool:
        """One ``name`` lies at the current place, on it or in a movable receptacle there, no closed door between."""
        container = self.state.at_place(name)
        return container is not None and self._open(self.state.place) and self._open(container)

    def _pickup_from(self, name: str, target: str = "") -> tuple[str, str] | None:
        """(container, the receptacle where it lies) that a PickupObject of ``name`` takes from
        (``SceneWorldBuilder.pickup_from``; in the plan's world: at the place)."""
        if isinstance(self.builder, SceneWorldBuilder):
            return self.builder.pickup_from(self.state, name, target)
        container = self.state.at_place(name)
        return None if container is None else (container, self.state.place)

    def _within_reach(self, name: str) -> bool:
        """One ``name`` lies at the place or a receptacle within reach (``near``), no closed door between."""
        container = self.builder.near(self.state, name)
        if container is None:
            return False
        top = container if is_fixed_receptacle(container) else self.state.top_container(container)
        return self._open(container) and (top is None or self._open(top))

    def _basin(self, fixture: str) -> str | None:
        """The basin whose ``fixture`` (Faucet) the agent can switch: the place's, else one within reach."""
        if FIXTURES.get(class_of(self.state.place)) == fixture:
            return self.state.place
        return next((key for basin, of in FIXTURES.items() if of == fixture
                     if (key := self.builder.in_reach(self.state, basin)) is not None), None)

    def _in_front(self, name: str) -> bool:
        return (self.builder.in_reach(self.state, name) is not None or self._basin(name) is not None
                or self._within_reach(name))

    def _addressed(self, name: str) -> str | None:
        """The key of the receptacle (or movable receptacle at the place) that a sub-goal naming ``name`` acts
        on; None where none is in front."""
        key = self.builder.in_reach(self.state, name)
        if key is not None or self._at_hand(name):
            return key or name
        return name if self._within_reach(name) and self._open(name) else None

    def check(self, subgoal: SubGoal, target: str = "") -> tuple[str, str]:
        """Why ``subgoal`` cannot be done now: (a word of ``refusals.REFUSALS``, the words for a reader); ("", "")
        when its preconditions hold. ``target``: a Navigate's instance hint (``Step.target``)."""
        state, action, name, receptacle = self.state, subgoal.action, subgoal.object, subgoal.receptacle
        if action == "Stop":
            return "", ""
        if action == "Navigate":
            if state.held is not None and state.held in (name, sliced_name(name)):
                return "already_holding", f"{state.held} is in hand"
            place = self.builder.destination(state, name, target)
            if place is None and self.builder.lies_hidden(state, name):
                return "inside_closed", f"every {name} of this room is behind a closed door"
            if place is None:
                return "not_in_room", f"there is no {name} in this room"
            if place == state.place:
                return "already_there", f"the agent stands at {name} already"
            return "", ""
        if action == "PickupObject":
            if state.held is not None:
                return "hand_full", f"the hand holds {state.held}"
            if not is_pickupable(name):
                return "not_pickupable", f"{name} cannot be picked up"
            taken = self._pickup_from(name, target)
            if taken is None:
                return "not_here", f"no {name} within reach at {state.place}"
            if not (self._open(taken[0]) and self._open(taken[1])):
                return "inside_closed", f"{name} is behind a closed door at {state.place}"
            return "", ""
        if action == "PutObject":
            if state.held is None:
                return "hand_empty", f"{name} is not in hand: the hand is empty"
            if state.held != name:
                return "not_held", f"{name} is not in hand: the hand holds {state.held}"
            if receptacle == EMPTY:
                return "no_receptacle", "PutObject needs a receptacle"
            key = self._addressed(receptacle)
            if key is None:
                return "not_in_front", f"{receptacle} is not in front"
            return ("", "") if self._open(key) else ("inside_closed", f"{receptacle} is closed")
        if action in ("OpenObject", "CloseObject"):
            if name not in OPENS:
                return "not_openable", f"{name} does not open"
            key = self._addressed(name)
            if key is None:
                return "not_in_front", f"{name} is not in front"
            if action == "OpenObject" and key in state.opened:
                return "already_open", f"{name} is open"
            if action == "CloseObject" and key not in state.opened:
                return "already_closed", f"{name} is closed"
            return "", ""
        if action in ("ToggleObjectOn", "ToggleObjectOff"):
            if name not in TOGGLEABLE:
                return "not_toggleable", f"{name} does not switch on or off"
            if not self._in_front(name):
                return "not_in_front", f"{name} is not in front"
            on = self.builder.key(state, name) in state.toggled_on
            if action == "ToggleObjectOn" and on:
                return "already_on", f"{name} is on"
            if action == "ToggleObjectOff" and not on:
                return "already_off", f"{name} is off"
            return "", ""
        if action == "SliceObject":
            if state.held is None:
                return "hand_empty", "slicing needs a knife in hand: the hand is empty"
            if state.held not in KNIVES:
                return "no_knife", f"slicing needs a knife in hand, not {state.held}"
            if name not in SLICEABLE:
                return "not_sliceable", f"{name} cannot be sliced"
        return ("", "") if self._in_front(name) else ("not_in_front", f"{name} is not in front")

    def execute(self, subgoal: SubGoal, target: str = "") -> Result:
        """Apply ``subgoal``: unchanged world and success false where a precondition fails, else its effect
        (or the failure injected into it, reported as success). ``target``: a Navigate's instance hint, the
        ``Step.target`` of ALFRED's plan (the expert's replay passes it)."""
        reason, detail = self.check(subgoal, target)
        if reason:
            return Result(False, reason, detail)
        action = subgoal.action
        self.executed[action] += 1
        failure = next((f for f in self.failures if f.action == action and f.ordinal == self.executed[action]), None)
        if failure is not None and failure.kind == DROP:
            return Result(True, failure={"kind": DROP, "object": subgoal.object})
        if action == "Navigate":
            place = self.builder.destination(self.state, subgoal.object, target)
            if failure is not None and failure.kind == WRONG_NAVIGATION:
                intended = place
                rng = np.random.default_rng([self.seed, stable_hash(self.episode_id, failure.kind, failure.ordinal)])
                place = wrong_place(self.state, intended, rng)
                injected = {"kind": WRONG_NAVIGATION, "intended": intended, "shown": place}
                self.state.location = self.state.place = place
                return Result(True, failure=injected)
            self.state.location, self.state.place = subgoal.object, place
            self.state.contents.setdefault(place, [])
            self.builder.arrived(place)
        else:
            self._move_marks(subgoal, target)
            if isinstance(self.builder, SceneWorldBuilder):
                self.state = self.builder.apply(self.state, 0, subgoal, target)
            else:
                self.state = self.builder.apply(self.state, 0, subgoal)
        self._mark(subgoal)
        return Result(True)

    def _move_marks(self, subgoal: SubGoal, target: str = "") -> None:
        """Keep ``changes`` aligned with what ``builder.apply`` is about to do to the contents."""
        state, changes, action, name = self.state, self.changes, subgoal.action, subgoal.object
        if action == "PutObject":
            changes.of(state, self.builder.key(state, subgoal.receptacle)).append(changes.held)
            changes.held = set()
        elif action in ("PickupObject", "SliceObject"):
            taken = self._pickup_from(name, target)
            container = taken[0] if action == "PickupObject" and taken else self.builder.near(state, name)
            marks = changes.of(state, container)
            index = state.contents[container].index(name)
            if action == "PickupObject":
                changes.held = marks.pop(index)
            else:
                marks[index:index + 1] = [set(marks[index]) for _ in range(SLICE_PIECES)]

    def _mark(self, subgoal: SubGoal) -> None:
        """What ALFRED's environment records: heated, cleaned, cooled (``goals.Changes``)."""
        state, action, name = self.state, subgoal.action, subgoal.object
        if action == "ToggleObjectOn" and name == "Microwave":
            receptacle, change = self.builder.key(state, name), HEATED
        elif action == "ToggleObjectOn" and self._basin(name) is not None:
            receptacle, change = self._basin(name), CLEANED
        elif action == "CloseObject" and name == "Fridge":
            receptacle, change = self.builder.key(state, name), COOLED
        else:
            return
        for marks in self.changes.of(state, receptacle):
            marks.add(change)


@dataclass
class Observation:
    """What a planner gets at one step: the frame, its detections message (as bags hold it), the instruction."""

    step: int
    stamp_ns: int
    image: np.ndarray
    detections: dict
    instruction: str


class EpisodeRun:
    """One episode closed loop: ``observation()`` and ``execute(subgoal)`` in turn until ``done``, then ``outcome()``.

    The episode ends at Stop or when ``step_limit`` sub-goals have been given (a failure; default
    ``default_step_limit``). Frames are drawn when first asked for at a step (planners that read none cost
    no rendering); a caller that asks at every step sees the same frames for the same sub-goals.
    """

    def __init__(self, episode: Episode, seed: int = 0, failure_rate: float = 0.0,
                 scene_objects: dict[str, list[str]] | None = None, size: int = 300,
                 step_limit: int | None = None, appearance: Appearance | None = None,
                 world: str | None = None) -> None:
        self.episode = episode
        self.world = world_of(episode, world)
        self.seed, self.failure_rate, self.size = seed, failure_rate, size
        self.appearance = appearance or Appearance()
        self.scene_objects = load_scene_objects() if scene_objects is None else scene_objects
        self.goal = Goal.from_episode(episode)
        self.step_limit = default_step_limit(episode) if step_limit is None else step_limit
        if self.step_limit < 1:
            raise InvalidInput(f"the step limit must be at least 1, got {self.step_limit}")
        self.reset()

    def reset(self) -> None:
        """The episode from its first step, its world as at the start."""
        self.executor = Executor(self.episode, self.seed, self.failure_rate, self.scene_objects, self.size,
                                 self.appearance, self.world)
        self.stopped = False
        #: Every step executed: where the agent stood and what it held before, the sub-goal, its report and
        #: the failure injected into it.
        self.steps_taken: list[dict] = []
        self._observation: Observation | None = None

    @property
    def steps(self) -> int:
        """Sub-goals executed so far."""
        return len(self.steps_taken)

    @property
    def failures(self) -> list[dict]:
        """The injected failures that struck, each with its ``step``."""
        return [{"step": taken["step"], **taken["failure"]} for taken in self.steps_taken if "failure" in taken]

    @property
    def precondition_failures(self) -> int:
        """Sub-goals refused so far (a precondition failed)."""
        return sum("reason" in taken for taken in self.steps_taken)

    @property
    def done(self) -> bool:
        return self.stopped or self.steps >= self.step_limit

    def metadata(self) -> dict:
        """The ``alfred/episode`` JSON of this run: the episode's, with the seed, failure rate, frame size
        and step limit of the closed loop."""
        return {**self.episode.metadata("synthetic"), "closed_loop": True, "seed": self.seed,
                "failure_rate": self.failure_rate, "size": self.size, "step_limit": self.step_limit,
                "world": self.world, "render_version": RENDER_VERSION, **self.appearance.metadata()}

    def observation(self) -> Observation:
        """The current step's frame and detections (rendered once per step)."""
        if self._observation is None:
            stamp = step_stamp(self.steps)
            image, detections = self.executor.render(stamp)
            self._observation = Observation(self.steps, stamp, image, detections, self.episode.instruction)
        return self._observation

    def execute(self, subgoal: SubGoal, target: str = "") -> dict:
        """Execute the planner's sub-goal of this step: ``{"step", "success", "done"}`` (and ``"reason"`` where a
        precondition failed); ``target``: a Navigate's instance hint (``Executor.execute``)."""
        if self.done:
            raise InvalidInput(f"episode {self.episode.episode_id} is over (call reset() to run it again)")
        step = self.steps
        before = {"place": self.executor.state.place, "held": self.executor.state.held}
        if subgoal.action == "Stop":
            self.stopped, result = True, Result(True)
        else:
            result = self.executor.execute(subgoal, target)
        self._observation = None
        taken = {**before, "subgoal": subgoal.words(), "step": step, "success": result.success}
        if result.reason:
            taken["reason"], taken["detail"] = result.reason, result.detail
        if result.failure is not None:
            taken["failure"] = result.failure
        self.steps_taken.append(taken)
        report = {"step": step, "success": result.success, "done": self.done}
        if result.reason:
            report["reason"] = result.reason
        return report

    def trace(self) -> dict:
        """The run for reading back: the instruction, the expert's plan, every step taken and the outcome."""
        return {"episode": self.episode.episode_id, "instruction": self.episode.instruction,
                "expert_plan": [subgoal.words() for subgoal in self.episode.subgoals],
                "steps": list(self.steps_taken), "outcome": self.outcome()}

    def outcome(self) -> dict:
        """The ``alfred/outcome`` JSON: success (every goal condition met at Stop), the goal-condition ratio, steps."""
        met, total = self.goal.conditions(self.executor.state, self.executor.changes)
        return {"episode": self.episode.episode_id, "task_type": self.episode.task_type,
                "success": self.stopped and met == total, "goal_conditions": met / total,
                "conditions_met": met, "conditions": total, "steps": self.steps,
                "expert_steps": len(self.episode.steps), "step_limit": self.step_limit, "stopped": self.stopped,
                "failures_injected": len(self.failures), "failures": self.failures,
                "failures_planned": len(self.executor.failures), "precondition_failures": self.precondition_failures}
