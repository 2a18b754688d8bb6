"""ALFRED's vocabularies as data, and the index maps the model and the data share.

The class lists are ALFRED's own (askforalfred/alfred ``gen/constants.py``, commit
f91f4c0c, MIT license), copied from ``shared/data/alfred/vocab.json``.

Object vocabulary choice: the paper says 108 objects, but the json_2.1.0 plans also
interact with sliced pieces (``AppleSliced`` ...) and ``Faucet``, and ``PaintingHanger`` is
a receptacle that is not among the 108 (a Navigate destination can be any receptacle).
``OBJECTS`` is therefore ``"empty"`` + the 108 + those six extra targets + ``PaintingHanger``
(116 classes), so every real target maps to a class and nothing is dropped.
``RECEPTACLES`` is ``"empty"`` + ALFRED's 37 receptacle types (the paper's 38).
"""

from __future__ import annotations

EMPTY = "empty"

#: The paper's nine sub-goal actions.
ACTIONS: tuple[str, ...] = (
    "Navigate", "PickupObject", "PutObject", "OpenObject", "CloseObject",
    "ToggleObjectOn", "ToggleObjectOff", "SliceObject", "Stop",
)
INTERACTIONS: tuple[str, ...] = ACTIONS[1:8]

#: ALFRED's 108 object types.
ALFRED_OBJECTS: tuple[str, ...] = (
    "AlarmClock", "Apple", "ArmChair", "BaseballBat", "BasketBall", "Bathtub",
    "BathtubBasin", "Bed", "Blinds", "Book", "Boots", "Bowl", "Box", "Bread", "ButterKnife",
    "Cabinet", "Candle", "Cart", "CD", "CellPhone", "Chair", "Cloth", "CoffeeMachine",
    "CounterTop", "CreditCard", "Cup", "Curtains", "Desk", "DeskLamp", "DishSponge",
    "Drawer", "Dresser", "Egg", "FloorLamp", "Footstool", "Fork", "Fridge", "GarbageCan",
    "Glassbottle", "HandTowel", "HandTowelHolder", "HousePlant", "Kettle", "KeyChain",
    "Knife", "Ladle", "Laptop", "LaundryHamper", "LaundryHamperLid", "Lettuce",
    "LightSwitch", "Microwave", "Mirror", "Mug", "Newspaper", "Ottoman", "Painting", "Pan",
    "PaperTowel", "PaperTowelRoll", "Pen", "Pencil", "PepperShaker", "Pillow", "Plate",
    "Plunger", "Poster", "Pot", "Potato", "RemoteControl", "Safe", "SaltShaker",
    "ScrubBrush", "Shelf", "ShowerDoor", "ShowerGlass", "Sink", "SinkBasin", "SoapBar",
    "SoapBottle", "Sofa", "Spatula", "Spoon", "SprayBottle", "Statue", "StoveBurner",
    "StoveKnob", "DiningTable", "CoffeeTable", "SideTable", "TeddyBear", "Television",
    "TennisRacket", "TissueBox", "Toaster", "Toilet", "ToiletPaper", "ToiletPaperHanger",
    "ToiletPaperRoll", "Tomato", "Towel", "TowelHolder", "TVStand", "Vase", "Watch",
    "WateringCan", "Window", "WineBottle",
)

#: ALFRED's 37 receptacle types.
ALFRED_RECEPTACLES: tuple[str, ...] = (
    "ArmChair", "BathtubBasin", "Bed", "Bowl", "Box", "Cabinet", "Cart", "CoffeeMachine",
    "CoffeeTable", "CounterTop", "Cup", "Desk", "DiningTable", "Drawer", "Dresser",
    "Fridge", "GarbageCan", "HandTowelHolder", "LaundryHamper", "Microwave", "Mug",
    "Ottoman", "PaintingHanger", "Pan", "Plate", "Pot", "Safe", "Shelf", "SideTable",
    "SinkBasin", "Sofa", "StoveBurner", "TVStand", "Toaster", "Toilet", "ToiletPaperHanger",
    "TowelHolder",
)

#: Interaction targets of the plans beyond the 108.
EXTRA_TARGETS: tuple[str, ...] = (
    "AppleSliced", "BreadSliced", "Faucet", "LettuceSliced", "PotatoSliced", "TomatoSliced",
)

#: The Navigate conventions: a Navigate sub-goal's object is ALFRED's GotoLocation destination
#: (``location``, e.g. CounterTop) or the next interaction's object (``object``, e.g. Apple).
NAVIGATE_TARGETS: tuple[str, ...] = ("location", "object")

#: ALFRED's seven task types.
TASK_TYPES: tuple[str, ...] = (
    "pick_and_place_simple", "pick_two_obj_and_place", "look_at_obj_in_light",
    "pick_clean_then_place_in_recep", "pick_heat_then_place_in_recep",
    "pick_cool_then_place_in_recep", "pick_and_place_with_movable_recep",
)

#: Receptacles that can be picked up.
MOVABLE_RECEPTACLES: tuple[str, ...] = (
    "Bowl", "Box", "Cup", "Mug", "Plate", "Pan", "Pot",
)

#: Receptacles that open and close.
OPENABLE: tuple[str, ...] = (
    "Fridge", "Cabinet", "Microwave", "Drawer", "Safe", "Box",
)

OBJECTS: tuple[str, ...] = (
    (EMPTY,)
    + ALFRED_OBJECTS
    + EXTRA_TARGETS
    + tuple(r for r in ALFRED_RECEPTACLES if r not in ALFRED_OBJECTS)
)
RECEPTACLES: tuple[str, ...] = (EMPTY,) + ALFRED_RECEPTACLES

ACTION_INDEX: dict[str, int] = {name: i for i, name in enumerate(ACTIONS)}
OBJECT_INDEX: dict[str, int] = {name: i for i, name in enumerate(OBJECTS)}
RECEPTACLE_INDEX: dict[str, int] = {name: i for i, name in enumerate(RECEPTACLES)}
#: Lower-case ALFRED names (as in ``GotoLocation`` arguments) to their canonical spelling.
CANONICAL_NAME: dict[str, str] = {name.lower(): name for name in OBJECTS}


def class_id_of_label(label: object) -> int | None:
    """OBJECT_INDEX of a detector label (canonical or lower-case spelling); None if unknown or 'empty'."""
    if not isinstance(label, str):
        return None
    name = label if label in OBJECT_INDEX else CANONICAL_NAME.get(label.lower())
    return None if name is None or name == EMPTY else OBJECT_INDEX[name]


def vocabulary() -> dict[str, list[str]]:
    """The vocabularies as saved beside a checkpoint (``vocab.json``)."""
    return {"actions": list(ACTIONS), "objects": list(OBJECTS), "receptacles": list(RECEPTACLES)}
