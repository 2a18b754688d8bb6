"""A small world state simulated along a real ALFRED sub-goal sequence.

The state is what a camera could see: where the agent stands, which receptacle is in front
of it (``place``), what it holds, what lies on or in every receptacle, what is open, on or
sliced. Here one receptacle per class (ALFRED rooms can hold two counters; the plans name
classes, not instances, so one stands for all). A receptacle key may also name an instance,
``Class|x|y|z`` (``class_of``): the episode's own room (``scene_world``) keeps one per instance,
and ``WorldState.class_view`` shows such a state class by class (what the renderer draws).

Where things start is inferred from the plan itself (``initial_world``): an object lies
where the agent stood when it was first picked up or sliced (the ``location`` of the
Navigate before, i.e. ``Step.location``). Where ALFRED navigates to an object rather than a
receptacle (``Navigate Apple``), the object lies on the receptacle where it (or a piece of
it) is picked up later, else on a surface of that floor plan. A first pass over the plan
collects these starting places; the second pass simulates from the complete initial
state, so early frames already show objects that are only used later.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass, field

import numpy as np

from hapfi_ros.alfred.trajectories import Episode
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import EMPTY, MOVABLE_RECEPTACLES, OBJECT_INDEX, OPENABLE, RECEPTACLE_INDEX

#: Surfaces an object ALFRED navigates to directly may rest on (in order of preference).
SURFACES: tuple[str, ...] = (
    "CounterTop", "DiningTable", "SideTable", "Desk", "Dresser", "CoffeeTable", "Shelf", "TVStand",
)
#: Objects that stand on the floor by themselves: the agent faces them, not a receptacle.
STANDALONE: tuple[str, ...] = ("FloorLamp",)
#: Objects that slice into pieces, and how many pieces a slice leaves.
SLICEABLE: tuple[str, ...] = ("Apple", "Bread", "Lettuce", "Potato", "Tomato")
SLICE_PIECES = 3
#: What opens and closes: ALFRED's openable classes and the laptop (its plans close laptops).
OPENS: tuple[str, ...] = (*OPENABLE, "Laptop")
#: Fixtures that belong to a receptacle and are always drawn with it.
FIXTURES: dict[str, str] = {"SinkBasin": "Faucet", "BathtubBasin": "Faucet"}


def class_of(name: str) -> str:
    """The class of a receptacle key: ``CounterTop|-1.20|0.90|0.30`` -> ``CounterTop``; a class is its own."""
    return name.split("|", 1)[0]


def is_fixed_receptacle(name: str) -> bool:
    """A receptacle (class or instance) that stays where it is (a place the agent can stand in front of)."""
    name = class_of(name)
    return name in RECEPTACLE_INDEX and name != EMPTY and name not in MOVABLE_RECEPTACLES


def sliced_name(name: str) -> str:
    return f"{name}Sliced"


@dataclass
class WorldState:
    """What is where after some sub-goals; ``place`` is the receptacle (or standalone object) in view."""

    location: str
    place: str
    held: str | None = None
    contents: dict[str, list[str]] = field(default_factory=dict)
    opened: set[str] = field(default_factory=set)
    toggled_on: set[str] = field(default_factory=set)
    sliced: set[str] = field(default_factory=set)

    def copy(self) -> WorldState:
        return WorldState(self.location, self.place, self.held,
                          {key: list(value) for key, value in self.contents.items()},
                          set(self.opened), set(self.toggled_on), set(self.sliced))

    @property
    def receptacles(self) -> list[str]:
        """Every fixed receptacle of this world (the places the agent can face), sorted."""
        return sorted(name for name in self.contents if is_fixed_receptacle(name) or class_of(name) in STANDALONE)

    def container_of(self, name: str) -> str | None:
        """The receptacle that directly holds one ``name`` (None where nothing does)."""
        for receptacle, objects in self.contents.items():
            if name in objects:
                return receptacle
        return None

    def top_container(self, name: str) -> str | None:
        """The fixed receptacle an object rests on, through movable receptacles (Apple in Pan on CounterTop)."""
        container = self.container_of(name)
        seen = set()
        while container is not None and not is_fixed_receptacle(container) and container not in seen:
            seen.add(container)
            if container == self.held:
                return None
            container = self.container_of(container)
        return container

    def resting_places(self, name: str) -> list[tuple[str, str]]:
        """(container, fixed receptacle it rests on) of every ``name`` not in hand, in ``contents`` order."""
        found = []
        for receptacle, objects in self.contents.items():
            if name in objects:
                top = receptacle if is_fixed_receptacle(receptacle) else self.top_container(receptacle)
                if top is not None:
                    found.append((receptacle, top))
        return found

    def at_place(self, name: str, place: str | None = None) -> str | None:
        """The container of one ``name`` lying at the current place (or ``place``), directly or in a movable
        receptacle."""
        stack = [self.place if place is None else place]
        while stack:
            receptacle = stack.pop()
            objects = self.contents.get(receptacle, [])
            if name in objects:
                return receptacle
            stack.extend(o for o in objects if o in self.contents)
        return None

    def visible_contents(self, receptacle: str) -> list[str]:
        """What lies on or in ``receptacle`` that a camera in front of it sees (closed ones hide theirs)."""
        if class_of(receptacle) in OPENABLE and receptacle not in self.opened:
            return []
        return list(self.contents.get(receptacle, []))

    def class_view(self) -> WorldState:
        """This state class by class: each instance key as its class, the place's own instance for its class
        and the first instance in ``contents`` order for every other (the state itself where keys are classes)."""
        if not any("|" in key for key in self.contents):
            return self
        chosen: dict[str, str] = {class_of(self.place): self.place}
        for key in self.contents:
            chosen.setdefault(class_of(key), key)
        return WorldState(class_of(self.location), class_of(self.place), self.held,
                          {name: list(self.contents[key]) for name, key in chosen.items() if key in self.contents},
                          {name for name, key in chosen.items() if key in self.opened} | {
                              key for key in self.opened if "|" not in key},
                          {class_of(key) for key in self.toggled_on}, set(self.sliced))


class WorldBuilder:
    """Simulates one episode's plan; ``spawn`` records the objects the plan needs at its start.

    ``initial_world`` runs the plan twice: a probe from an empty room (``prepare`` first), whose spawns
    make the initial state, then the real pass after ``probed``. A subclass may infer more (``executable_world``).
    """

    def __init__(self, episode: Episode, scene: list[str], rng: np.random.Generator) -> None:
        self.episode = episode
        self.scene = scene
        self.rng = rng
        self.initial: dict[str, list[str]] = {}

    def support_for(self, step_index: int, name: str) -> str:
        """Where an object ALFRED navigates to rests: in what the plan opens before picking it up, on the
        receptacle where it (or a piece) is picked up, else on a surface of the floor plan."""
        for later in self.episode.steps[step_index + 1:]:
            action, target = later.subgoal.action, later.subgoal.object
            if action == "OpenObject" and is_fixed_receptacle(target):
                return target
            if action == "PickupObject" and target in (name, sliced_name(name)):
                if is_fixed_receptacle(later.location):
                    return later.location
                break
        return self.any_surface()

    def any_surface(self, exclude: Collection[str] = ()) -> str:
        """A surface of the floor plan drawn at random (none of ``exclude`` where there are others)."""
        surfaces = [s for s in SURFACES if s in self.scene and s not in exclude] or ["CounterTop"]
        return surfaces[int(self.rng.integers(len(surfaces)))]

    def prepare(self, probe: WorldState) -> None:
        """Before the probe: nothing here (a subclass may spawn what it knows lies somewhere from the start)."""

    def initially_open(self) -> set[str]:
        """What is open at the start: nothing."""
        return set()

    def probed(self) -> None:
        """The probe is over: the spawns it recorded are the initial state."""
        self.initial = {}

    def arrived(self, place: str) -> None:
        """The agent now stands at ``place`` (a subclass may remember it)."""

    def spawn(self, state: WorldState, receptacle: str, name: str) -> None:
        """Put ``name`` on ``receptacle`` now and in the initial state (it was there from the start)."""
        state.contents.setdefault(receptacle, []).append(name)
        self.initial.setdefault(receptacle, []).append(name)

    def locate(self, state: WorldState, step_index: int, name: str) -> str | None:
        """The fixed receptacle a ``name`` (else a piece of it) lies on; None where none lies anywhere."""
        return next((c for c in (state.top_container(n) for n in (name, sliced_name(name))) if c is not None), None)

    def arrive(self, state: WorldState, step_index: int, location: str) -> None:
        """The agent now stands at ``location``; find the receptacle it faces there."""
        state.location = location
        if is_fixed_receptacle(location) or location in STANDALONE:
            state.place = location
            state.contents.setdefault(location, [])
            return
        candidates = (location, sliced_name(location))
        found = self.locate(state, step_index, location)
        if found is None and state.held not in candidates:
            found = self.support_for(step_index, location)
            self.spawn(state, found, location)
        if found is not None:
            state.place = found

    def take(self, state: WorldState, name: str) -> None:
        """Remove one ``name`` from where it lies at the current place (spawning it there if the plan needs it)."""
        container = state.at_place(name)
        if container is None:
            container = state.place
            self.spawn(state, container, name)
        state.contents[container].remove(name)

    def apply(self, state: WorldState, step_index: int, subgoal: SubGoal) -> WorldState:
        """The state once ``subgoal`` has been done as planned."""
        state = state.copy()
        action, name, receptacle = subgoal.action, subgoal.object, subgoal.receptacle
        if action == "Navigate":
            self.arrive(state, step_index, name)
        elif action == "PickupObject":
            self.take(state, name)
            state.held = name
        elif action == "PutObject":
            if state.held == name:
                state.held = None
            state.contents.setdefault(receptacle, []).append(name)
        elif action == "OpenObject":
            state.opened.add(name)
        elif action == "CloseObject":
            state.opened.discard(name)
        elif action == "ToggleObjectOn":
            state.toggled_on.add(name)
        elif action == "ToggleObjectOff":
            state.toggled_on.discard(name)
        elif action == "SliceObject":
            state.sliced.add(name)
            if name in SLICEABLE and state.held != name:
                container = state.at_place(name)
                if container is None:
                    container = state.place
                    self.spawn(state, container, name)
                objects = state.contents[container]
                index = objects.index(name)
                objects[index:index + 1] = [sliced_name(name)] * SLICE_PIECES
        return state


def scene_receptacles(scene: list[str]) -> list[str]:
    """The fixed receptacles a floor plan has."""
    return sorted(name for name in set(scene) if is_fixed_receptacle(name))


#: Classes a detector (or a reader of the frame) confuses with each other; the renderer puts them beside
#: an episode's own classes so that finding the target means grounding the instruction, not spotting a class.
CONFUSABLE: dict[str, tuple[str, ...]] = {
    "Knife": ("ButterKnife",), "ButterKnife": ("Knife",), "Pot": ("Pan",), "Pan": ("Pot",),
    "Cup": ("Mug",), "Mug": ("Cup",), "FloorLamp": ("DeskLamp",), "Spoon": ("Spatula", "Ladle"),
    "Spatula": ("Spoon",), "Ladle": ("Spoon",), "Pen": ("Pencil",), "Pencil": ("Pen",),
    "SaltShaker": ("PepperShaker",), "PepperShaker": ("SaltShaker",), "Towel": ("HandTowel",),
    "HandTowel": ("Towel",), "SoapBar": ("SoapBottle",), "SoapBottle": ("SoapBar",),
}
#: Probability that an episode's confusable partners (and whole/sliced twins) are put in the room.
CONFUSABLE_P = 0.6


def confusable_partners(used: set[str]) -> list[str]:
    """Classes that look like an episode's own: the CONFUSABLE partners, and the sliced pieces of a
    sliceable it never slices (or the whole of one it does), none of them the episode's own classes."""
    partners = {partner for name in used for partner in CONFUSABLE.get(name, ())}
    for name in SLICEABLE:
        if name in used and sliced_name(name) not in used:
            partners.add(sliced_name(name))
        elif sliced_name(name) in used:
            partners.add(name)
    return sorted(partners - used)


def add_distractors(contents: dict[str, list[str]], scene: list[str], exclude: set[str],
                    rng: np.random.Generator, confusable: Sequence[str] = ()) -> None:
    """Scatter 0-3 small objects of the floor plan on each receptacle (never the classes in ``exclude``),
    then, with probability CONFUSABLE_P, each ``confusable`` class on one receptacle drawn at random."""
    fixed = sorted(name for name in contents if is_fixed_receptacle(name))
    pool = sorted(name for name in set(scene)
                  if name in OBJECT_INDEX and not is_fixed_receptacle(name) and name not in exclude
                  and name not in confusable and name not in STANDALONE and name not in FIXTURES.values()
                  and name in SMALL_OBJECTS)
    if pool:
        for receptacle in fixed:
            for _ in range(int(rng.choice(4, p=(0.3, 0.35, 0.25, 0.1)))):
                contents[receptacle].insert(int(rng.integers(len(contents[receptacle]) + 1)),
                                            pool[int(rng.integers(len(pool)))])
    surfaces = [name for name in fixed if name not in STANDALONE]
    if not surfaces or rng.random() >= CONFUSABLE_P:
        return
    for name in confusable:
        if name in exclude or name in STANDALONE:
            continue
        receptacle = surfaces[int(rng.integers(len(surfaces)))]
        contents[receptacle].insert(int(rng.integers(len(contents[receptacle]) + 1)), name)


#: Objects that can lie on a receptacle (the ones that make sense as distractors).
SMALL_OBJECTS: frozenset[str] = frozenset((
    "AlarmClock", "Apple", "BaseballBat", "BasketBall", "Book", "Boots", "Bowl", "Box", "Bread",
    "ButterKnife", "Candle", "CD", "CellPhone", "Cloth", "CreditCard", "Cup", "DishSponge", "Egg",
    "Fork", "Glassbottle", "HandTowel", "Kettle", "KeyChain", "Knife", "Ladle", "Laptop", "Lettuce",
    "Mug", "Newspaper", "Pan", "PaperTowelRoll", "Pen", "Pencil", "PepperShaker", "Pillow", "Plate",
    "Plunger", "Pot", "Potato", "RemoteControl", "SaltShaker", "ScrubBrush", "SoapBar", "SoapBottle",
    "Spatula", "Spoon", "SprayBottle", "Statue", "TeddyBear", "TennisRacket", "TissueBox",
    "ToiletPaper", "Tomato", "Towel", "Vase", "Watch", "WateringCan", "WineBottle",
))


def initial_world(episode: Episode, scene: list[str], rng: np.random.Generator,
                  builder: WorldBuilder | None = None) -> tuple[WorldState, WorldBuilder]:
    """The state before the first sub-goal, and the builder that steps it along the plan (a
    ``WorldBuilder`` of this episode, scene and rng unless another is given).

    The agent starts in front of a receptacle of the room drawn at random (not the first target).
    """
    builder = WorldBuilder(episode, scene, rng) if builder is None else builder
    places = {step.location for step in episode.steps if is_fixed_receptacle(step.location)}
    places |= {step.subgoal.receptacle for step in episode.steps if is_fixed_receptacle(step.subgoal.receptacle)}
    receptacles = sorted(set(scene_receptacles(scene)) | places)
    probe = WorldState(location=receptacles[0], place=receptacles[0],
                       contents={name: [] for name in receptacles})
    builder.prepare(probe)
    for index, step in enumerate(episode.steps):
        probe = builder.apply(probe, index, step.subgoal)
    contents = {name: list(builder.initial.get(name, [])) for name in receptacles}
    for name, objects in builder.initial.items():
        contents.setdefault(name, list(objects))
    used = {name for step in episode.steps for name in (step.subgoal.object, step.subgoal.receptacle, step.location)}
    partners = confusable_partners(used)
    used |= {sliced_name(name) for name in used}
    add_distractors(contents, scene, used, rng, partners)
    start = receptacles[int(rng.integers(len(receptacles)))]
    builder.probed()
    state = WorldState(location=start, place=start, contents=contents, opened=builder.initially_open())
    return state, builder


def simulate(episode: Episode, scene: list[str], rng: np.random.Generator) -> list[WorldState]:
    """The state before each sub-goal of the plan and after the last (len(steps) + 1 states)."""
    state, builder = initial_world(episode, scene, rng)
    states = [state]
    for index, step in enumerate(episode.steps):
        state = builder.apply(state, index, step.subgoal)
        states.append(state)
    return states
