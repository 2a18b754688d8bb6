"""Egocentric frames of a simulated world state, and what a noisy detector returns for them.

What a frame shows (and nothing else):
- the receptacle the agent faces, large in the lower half, with what lies on or in it (a closed
  openable hides its contents; an open one shows its dark interior and its door swung aside);
  switched-on things glow (lamp halo, lit microwave window, running faucet water); sliced
  objects lie as pieces; an open laptop shows its lid;
- what the agent holds, in the lower right over a hand;
- a room behind: 0 to 3 other receptacles of the room at a distance with what lies on them,
  drawn small (probabilities 0.30, 0.35, 0.25, 0.10), chosen uniformly among the room's other
  receptacles, fixed per place for an episode (the same camera sees the same room each time it
  comes back). The next Navigate destination is thus in view only by chance: measured over
  every other valid_seen episode at seed 0, the detector reports the destination in the frame
  of a Navigate step in 20% of them at 112 px and 24% at 300 px (false positives and the agent
  already standing there included); small distant boxes are mostly missed (see ``detect``);
- the layout (box positions, wall and floor colours, where each object lies) drawn per place
  and episode; lighting gain, tint, a low-frequency shading field and a small camera shift
  drawn per frame, so that no fixed pixel carries the answer.

Two scene styles (``cameras.SCENE_STYLES``, ``hapfi synth --scene-style``) draw the same scene:
- ``plain`` (``PLAIN_STYLE``, the default until the shipped rows are retrained; what they were trained
  on): every class has one look everywhere, a colour, an accent colour, a shape and a texture derived
  from its name (``class_look``); fixed colours for glow, water, the hand and dark details;
- ``randomised`` (``RandomisedStyle``, domain randomisation, drawn per episode from its own stream):
  every class's hue shifted anywhere on the circle, its saturation and brightness scaled, its texture
  and pattern size drawn anew (shapes and sizes kept); walls and floors of any colour with patterns
  (stripes, tiles, grids, mottling) and clutter that is no class; glow, water, hand and dark details
  recoloured; a light level, tint and gradient over the frame; a camera
  (``cameras.PhotometricCamera.randomised``: resolution, blur, colour response, sensor noise,
  sometimes monochrome or JPEG). No class can be told by a fixed colour.
The randomised style changes how things look, never where they are: it draws from its own streams,
so the world, the failures, the boxes, the frame labels and the detections of an episode are the
same in both styles at a seed, and the plain frames stay bit for bit what they were.
``docs/randomised_grid.png`` (one episode a row, its detections drawn) was made with ``hapfi synth
--alfred-dir ../shared/data/alfred/alfred-json_2.1.0-valid_seen.tar.xz --out /tmp/randomised --limit 7
--failure-rate 0.5 --seed 3 --scene-style randomised --grid docs/randomised_grid.png``.

``RENDER_VERSION`` counts changes to what both styles share (the world drawn, its layout, boxes and
detections) and to the plain look; each bag records it beside its ``scene_style`` (``synth.Appearance``).
The randomised style came with version 2 unchanged, because the plain frames, the detections and the
shipped checkpoints and bags made of them were unchanged. Version 3 is the episode's own room
(``synth.render_episode`` draws the scene world where the episode carries its ALFRED scene): real
trajectories render other rooms, so cached protocol renders of version 2 are stale; the plan world, which
the fixture episodes and the bundled bags were drawn in, is unchanged. A later change to the randomised
look bumps ``RANDOMISED_STYLE_VERSION``, recorded beside the style in randomised bags.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import cache, lru_cache

import cv2
import numpy as np

from hapfi_ros.alfred.world import FIXTURES, STANDALONE, WorldState
from hapfi_ros.cameras import SCENE_STYLES, PhotometricCamera
from hapfi_ros.errors import InvalidInput
from hapfi_ros.vocab import OBJECT_INDEX, OPENABLE

#: Bumped whenever what a plain frame or a detection shows changes (module docstring); cached renders of another
#: version are stale.
#: 2: distractors include classes confusable with the episode's own (``world.CONFUSABLE``).
#: 3: an episode that carries its ALFRED scene is drawn in its own room (``scene_world``); the plan world's
#: frames are version 2's bit for bit.
RENDER_VERSION = 3
#: Bumped whenever the randomised style's look changes (recorded in randomised bags as ``style_version``).
RANDOMISED_STYLE_VERSION = 1
#: Side of the grid of ``frame_labels``' patch classes (the model's 14 x 14 patch grid).
LABEL_GRID = 14

SHAPES = ("rect", "ellipse", "triangle", "diamond", "capsule", "hexagon")
TEXTURES = ("solid", "hstripes", "vstripes", "dots", "checker", "diagonal")
#: The textures the randomised style draws from (objects and backgrounds).
RANDOM_TEXTURES = (*TEXTURES, "grid", "mottled")
#: How many other receptacles a room view shows at a distance, with these probabilities.
BACKGROUND_COUNT_P = (0.30, 0.35, 0.25, 0.10)
LARGE_OBJECTS = frozenset(("Laptop", "Pillow", "BasketBall", "TennisRacket", "BaseballBat", "Box", "Pot", "Pan",
                           "TeddyBear", "Kettle", "Plate", "Newspaper", "Boots", "Statue", "Vase", "DeskLamp"))
SMALL_OBJECTS = frozenset(("CreditCard", "KeyChain", "Pen", "Pencil", "CD", "Watch", "SoapBar", "Egg",
                           "SaltShaker", "PepperShaker", "Spoon", "Fork", "ButterKnife", "CellPhone"))
GLOW = (255, 236, 140)
WATER = (90, 160, 255)
SKIN = (214, 170, 140)
HANDLE = (40, 40, 40)
WINDOW_OFF = (30, 30, 36)


def stable_hash(*parts: object) -> int:
    """A hash that is the same in every process (Python's ``hash`` is salted)."""
    return zlib.crc32("|".join(str(part) for part in parts).encode())


@dataclass(frozen=True)
class Look:
    color: tuple[int, int, int]
    accent: tuple[int, int, int]
    shape: str
    texture: str
    aspect: float
    scale: float
    #: The pattern's period is the sprite's smaller side divided by this.
    period_divisor: int = 5


def _hsv_rgb(hue: float, saturation: float, value: float) -> tuple[int, int, int]:
    pixel = np.uint8([[[int(hue * 179) % 180, int(saturation * 255), int(value * 255)]]])
    return tuple(int(c) for c in cv2.cvtColor(pixel, cv2.COLOR_HSV2RGB)[0, 0])


@cache
def class_look(name: str) -> Look:
    """The look of a class, the same in every frame (sliced pieces keep their whole's colour)."""
    base = name[:-len("Sliced")] if name.endswith("Sliced") else name
    h = stable_hash("look", base)
    color = _hsv_rgb((h % 997) / 997, 0.45 + (h >> 10) % 50 / 100, 0.45 + (h >> 16) % 50 / 100)
    accent = _hsv_rgb(((h % 997) / 997 + 0.5) % 1, 0.6, 0.35 + (h >> 20) % 30 / 100)
    scale = 1.35 if base in LARGE_OBJECTS else 0.7 if base in SMALL_OBJECTS else 1.0
    if name != base:
        return Look(color, (240, 228, 196), "ellipse", "core", 1.6, 0.6)
    return Look(color, accent, SHAPES[(h >> 4) % len(SHAPES)], TEXTURES[(h >> 7) % len(TEXTURES)],
                0.55 + ((h >> 12) % 100) / 90, scale)


def _shape_mask(shape: str, height: int, width: int) -> np.ndarray:
    mask = np.zeros((height, width), np.uint8)
    w, h = width - 1, height - 1
    if shape == "rect":
        mask[:] = 1
    elif shape == "ellipse":
        cv2.ellipse(mask, (w // 2, h // 2), (max(w // 2, 1), max(h // 2, 1)), 0, 0, 360, 1, -1)
    elif shape == "triangle":
        cv2.fillPoly(mask, [np.array([[w // 2, 0], [w, h], [0, h]], np.int32)], 1)
    elif shape == "diamond":
        cv2.fillPoly(mask, [np.array([[w // 2, 0], [w, h // 2], [w // 2, h], [0, h // 2]], np.int32)], 1)
    elif shape == "capsule":
        radius = max(min(w, h) // 2, 1)
        cv2.rectangle(mask, (0, radius // 2), (w, h - radius // 2), 1, -1)
        cv2.ellipse(mask, (w // 2, radius // 2), (w // 2, radius // 2), 0, 0, 360, 1, -1)
    else:
        q = w // 4
        cv2.fillPoly(mask, [np.array([[q, 0], [w - q, 0], [w, h // 2], [w - q, h], [q, h], [0, h // 2]],
                                     np.int32)], 1)
    return mask.astype(bool)


def _texture(texture: str, height: int, width: int, divisor: int = 5, seed: int = 0) -> np.ndarray:
    """Where the accent colour goes (bool, height x width); ``seed`` draws the mottling."""
    yy, xx = np.ogrid[:height, :width]
    period = max(3, min(height, width) // divisor)
    if texture == "hstripes":
        return (yy // period) % 2 == 1
    if texture == "vstripes":
        return (xx // period) % 2 == 1
    if texture == "checker":
        return ((yy // period) + (xx // period)) % 2 == 1
    if texture == "diagonal":
        return ((yy + xx) // period) % 2 == 1
    if texture == "dots":
        return ((yy % period) - period // 2) ** 2 + ((xx % period) - period // 2) ** 2 <= (period // 3) ** 2
    if texture == "core":
        return ((yy - height / 2) / (height / 3 + 1e-6)) ** 2 + ((xx - width / 2) / (width / 3 + 1e-6)) ** 2 <= 1
    if texture == "grid":
        return (yy % period < max(1, period // 4)) | (xx % period < max(1, period // 4))
    if texture == "mottled":
        coarse = np.random.default_rng(seed).normal(size=(height // period + 2, width // period + 2))
        return cv2.resize(coarse.astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC) > 0
    return np.zeros((height, width), bool)


@lru_cache(maxsize=8192)
def _sprite(look: Look, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(RGB patch, mask) of one look at one pixel size."""
    mask = _shape_mask(look.shape, height, width)
    texture = _texture(look.texture, height, width, look.period_divisor, stable_hash(look))
    pattern = np.broadcast_to(texture, (height, width))
    patch = np.where(pattern[..., None], np.uint8(look.accent), np.uint8(look.color)).astype(np.uint8)
    return patch, mask


def _paste(image: np.ndarray, look: Look, box: tuple[float, float, float, float]) -> tuple[int, int, int, int] | None:
    """Draw a sprite of ``look`` into ``box`` (pixels), clipped to the image; returns the drawn box."""
    size_y, size_x = image.shape[:2]
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    patch, mask = _sprite(look, y1 - y0, x1 - x0)
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, size_x), min(y1, size_y)
    if cx1 - cx0 < 1 or cy1 - cy0 < 1:
        return None
    sub_patch = patch[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]
    sub_mask = mask[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]
    np.copyto(image[cy0:cy1, cx0:cx1], sub_patch, where=sub_mask[..., None])
    return cx0, cy0, cx1, cy1


@dataclass(frozen=True)
class PlaceView:
    """The camera at one place of one episode: fixed boxes and colours (unit coordinates)."""

    box: tuple[float, float, float, float]
    horizon: float
    wall: tuple[int, int, int]
    floor: tuple[int, int, int]
    background: tuple[tuple[str, tuple[float, float, float, float]], ...]
    key: int


def place_view(episode_key: int, place: str, receptacles: list[str]) -> PlaceView:
    """The layout of the view at ``place``: where the receptacle stands, the room behind it."""
    rng = np.random.default_rng([episode_key, stable_hash("place", place)])
    horizon = float(rng.uniform(0.42, 0.58))
    x0, x1 = rng.uniform(0.06, 0.24), rng.uniform(0.74, 0.94)
    y0, y1 = horizon + rng.uniform(-0.06, 0.06), rng.uniform(0.9, 1.0)
    wall = _hsv_rgb(rng.uniform(0, 1), rng.uniform(0.05, 0.25), rng.uniform(0.55, 0.85))
    floor = _hsv_rgb(rng.uniform(0, 1), rng.uniform(0.1, 0.35), rng.uniform(0.3, 0.6))
    others = [name for name in receptacles if name != place]
    count = min(int(rng.choice(len(BACKGROUND_COUNT_P), p=BACKGROUND_COUNT_P)), len(others))
    chosen = [others[i] for i in rng.choice(len(others), size=count, replace=False)] if count else []
    background = []
    slots = rng.permutation(3)[:count]
    for name, slot in zip(chosen, slots, strict=True):
        width = rng.uniform(0.12, 0.2)
        left = slot / 3 + rng.uniform(0.01, 1 / 3 - width - 0.01)
        top = horizon - rng.uniform(0.12, 0.2)
        background.append((name, (left, top, left + width, top + width * rng.uniform(0.6, 1.0))))
    return PlaceView((x0, y0, x1, y1), horizon, wall, floor, tuple(background), stable_hash(episode_key, place))


@dataclass
class Drawn:
    """One thing drawn into the frame: its class and pixel box, and how it was drawn."""

    label: str
    box: tuple[int, int, int, int]
    role: str  # "place", "content", "background", "held", "fixture"


def _object_box(name: str, anchor_x: float, base_y: float, unit: float) -> tuple[float, float, float, float]:
    look = class_look(name)
    height = unit * look.scale
    width = height * look.aspect
    return anchor_x - width / 2, base_y - height, anchor_x + width / 2, base_y


def _draw_receptacle(image: np.ndarray, state: WorldState, name: str, box: tuple[float, float, float, float],
                     key: int, role: str, drawn: list[Drawn], style: SceneStyle) -> None:
    """A receptacle with what is visible on/in it; ``box`` in pixels."""
    x0, y0, x1, y1 = box
    width, height = x1 - x0, y1 - y0
    placed = _paste(image, style.look(name), box)
    if placed is None:
        return
    drawn.append(Drawn(name, placed, role))
    inner = (int(x0 + 0.1 * width), int(y0 + 0.12 * height), int(x1 - 0.1 * width), int(y0 + 0.7 * height))
    if name in OPENABLE:
        if name in state.opened:
            color = tuple(int(c * 0.3) for c in style.look(name).color)
            cv2.rectangle(image, inner[:2], inner[2:], color, -1)
            door = np.array([[x0, y0], [x0 - 0.18 * width, y0 + 0.08 * height],
                             [x0 - 0.18 * width, y1 - 0.08 * height], [x0, y1]], np.int32)
            cv2.fillPoly(image, [door], style.look(name).accent)
        else:
            cv2.rectangle(image, (int(x1 - 0.14 * width), int(y0 + 0.3 * height)),
                          (int(x1 - 0.1 * width), int(y0 + 0.6 * height)), style.handle, -1)
        if name == "Microwave":
            window = style.glow if name in state.toggled_on else style.window
            if name not in state.opened:
                cv2.rectangle(image, (inner[0], inner[1]), (int(x1 - 0.3 * width), inner[3]), window, -1)
            elif name in state.toggled_on:
                cv2.rectangle(image, inner[:2], inner[2:], style.glow, 2)
    elif name in state.toggled_on:
        cv2.circle(image, (int((x0 + x1) / 2), int(y0)), int(0.3 * width), style.glow, -1)
    fixture = FIXTURES.get(name)
    if fixture is not None:
        fx = (x0 + 0.42 * width, y0 - 0.18 * height, x0 + 0.58 * width, y0 + 0.05 * height)
        spot = _paste(image, style.look(fixture), fx)
        if spot is not None:
            drawn.append(Drawn(fixture, spot, "fixture"))
            if fixture in state.toggled_on:
                cv2.rectangle(image, (int(fx[0] + 0.35 * (fx[2] - fx[0])), int(fx[3])),
                              (int(fx[2] - 0.35 * (fx[2] - fx[0])), int(y0 + 0.5 * height)), style.water, -1)
    contents = state.visible_contents(name)
    if not contents:
        return
    base_y = inner[3] if name in OPENABLE else y0 + 0.3 * height
    unit = min(0.42 * height, 0.3 * width)
    seen: dict[str, int] = {}
    for item in contents:
        seen[item] = seen.get(item, 0) + 1
        spot = stable_hash(key, name, item, seen[item]) % 1000 / 1000
        anchor = inner[0] + (inner[2] - inner[0]) * (0.08 + 0.84 * spot)
        item_box = _object_box(item, anchor, base_y, unit)
        if item in state.contents and item not in STANDALONE:
            _draw_receptacle(image, state, item, item_box, key, role if role == "background" else "content", drawn,
                             style)
            continue
        placed = _paste(image, style.look(item), item_box)
        if placed is not None:
            drawn.append(Drawn(item, placed, role if role == "background" else "content"))
            if item in state.opened:
                lid = (item_box[0], item_box[1] - 0.8 * (item_box[3] - item_box[1]), item_box[2], item_box[1])
                cv2.rectangle(image, tuple(int(v) for v in lid[:2]), tuple(int(v) for v in lid[2:]),
                              style.look(item).accent, -1)
            if item in state.toggled_on:
                cv2.circle(image, (int(anchor), int(item_box[1])), int(0.5 * (item_box[2] - item_box[0])), style.glow,
                           -1)


def render_view(state: WorldState, view: PlaceView, size: int, rng: np.random.Generator,
                style: SceneStyle | None = None) -> tuple[np.ndarray, list[Drawn]]:
    """The frame the agent sees in ``state`` (RGB uint8, size x size) drawn in ``style`` (default
    ``PLAIN_STYLE``), and the things drawn into it (the same in every style)."""
    style = PLAIN_STYLE if style is None else style
    image = np.empty((size, size, 3), np.uint8)
    shift_x, shift_y = rng.uniform(-0.02, 0.02, size=2)
    style.backdrop(image, view, max(int((view.horizon + shift_y) * size), 0))
    drawn: list[Drawn] = []
    for name, (bx0, by0, bx1, by1) in view.background:
        box = ((bx0 + shift_x) * size, (by0 + shift_y) * size, (bx1 + shift_x) * size, (by1 + shift_y) * size)
        _draw_receptacle(image, state, name, box, view.key, "background", drawn, style)
    x0, y0, x1, y1 = view.box
    box = ((x0 + shift_x) * size, (y0 + shift_y) * size, (x1 + shift_x) * size, (y1 + shift_y) * size)
    if state.place in STANDALONE:
        centre = (box[0] + box[2]) / 2
        box = (centre - 0.15 * size, box[1] - 0.25 * size, centre + 0.15 * size, box[3])
    _draw_receptacle(image, state, state.place, box, view.key, "place", drawn, style)
    if state.held is not None:
        cv2.ellipse(image, (int(0.8 * size), int(1.02 * size)), (int(0.16 * size), int(0.1 * size)), -20, 0, 360,
                    style.skin, -1)
        held_box = _object_box(state.held, 0.74 * size, 0.97 * size, 0.24 * size)
        _draw_receptacle(image, state, state.held, held_box, view.key, "held", drawn, style)
    return style.finish(image, rng), drawn


def frame_labels(state: WorldState, drawn: list[Drawn], size: int) -> dict[str, object]:
    """What the simulator knows about a frame, for training only (never in a bag or on a topic).

    ``place`` and ``held``: OBJECT_INDEX of the receptacle in front and of the held object (0 = none);
    ``place_open`` / ``place_on``: whether the receptacle in front is open, or on (its faucet included);
    ``patch_classes``: (14, 14) int64 OBJECT_INDEX of the thing drawn on top at each patch centre (0 = none);
    ``in_view``: the OBJECT_INDEX of every class drawn.
    """
    centres = (np.arange(LABEL_GRID) + 0.5) * size / LABEL_GRID
    patches = np.zeros((LABEL_GRID, LABEL_GRID), np.int64)
    for thing in drawn:  # in drawing order: later things lie on top
        x0, y0, x1, y1 = thing.box
        rows, columns = (centres >= y0) & (centres < y1), (centres >= x0) & (centres < x1)
        patches[np.ix_(rows, columns)] = OBJECT_INDEX.get(thing.label, 0)
    fixture = FIXTURES.get(state.place)
    return {"place": OBJECT_INDEX.get(state.place, 0),
            "held": OBJECT_INDEX.get(state.held, 0) if state.held is not None else 0,
            "place_open": state.place in state.opened,
            "place_on": state.place in state.toggled_on or (fixture is not None and fixture in state.toggled_on),
            "patch_classes": patches,
            "in_view": sorted({OBJECT_INDEX[thing.label] for thing in drawn if thing.label in OBJECT_INDEX})}


def _light(image: np.ndarray, rng: np.random.Generator, episode_light: np.ndarray | None = None) -> np.ndarray:
    """Per-frame lighting: gain, tint and a smooth shading field (times ``episode_light``, size x size x 3)."""
    size = image.shape[0]
    field = cv2.resize(rng.normal(0.0, 0.08, size=(4, 4)).astype(np.float32), (size, size),
                       interpolation=cv2.INTER_LINEAR)
    gain = (rng.uniform(0.75, 1.2) * rng.uniform(0.92, 1.08, size=3)).astype(np.float32)
    lit = image.astype(np.float32)  # in place from here: the same products in the same order, fewer copies
    lit *= gain
    field += 1.0
    lit *= field[..., None]
    if episode_light is not None:
        lit *= episode_light
    return np.clip(lit, 0, 255, out=lit).astype(np.uint8)



class SceneStyle:
    """How a scene is drawn: this base is the plain style (``class_look``, the fixed colours, ``_light``)."""

    name = "plain"
    glow, water, skin, handle, window = GLOW, WATER, SKIN, HANDLE, WINDOW_OFF

    def look(self, name: str) -> Look:
        """How a class looks in this style (its geometry, ``shape``, ``aspect`` and ``scale``, is ``class_look``'s)."""
        return class_look(name)

    def backdrop(self, image: np.ndarray, view: PlaceView, horizon: int) -> None:
        """Fill ``image`` with the wall above row ``horizon`` and the floor below it."""
        image[:horizon] = view.wall
        image[horizon:] = view.floor

    def finish(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The drawn frame as the camera gives it (``rng``: the episode's stream, drawn from as in every style)."""
        return _light(image, rng)


PLAIN_STYLE = SceneStyle()


class RandomisedStyle(SceneStyle):
    """Domain randomisation: one episode's look, drawn from (``episode_key``, the class or place) only, so the
    world's own stream, and with it every box and detection, is the plain style's (module docstring)."""

    name = "randomised"

    def __init__(self, episode_key: int) -> None:
        rng = np.random.default_rng([episode_key, stable_hash("style")])
        self.key = episode_key
        self.glow = _hsv_rgb(rng.uniform(0, 1), rng.uniform(0.1, 0.6), 1.0)
        self.water = _hsv_rgb(rng.uniform(0, 1), rng.uniform(0.3, 0.8), rng.uniform(0.7, 1.0))
        self.skin = _hsv_rgb(rng.uniform(0, 1), rng.uniform(0.0, 0.7), rng.uniform(0.2, 0.95))
        self.handle = _hsv_rgb(rng.uniform(0, 1), rng.uniform(0.0, 0.6), rng.uniform(0.05, 0.3))
        self.window = _hsv_rgb(rng.uniform(0, 1), rng.uniform(0.0, 0.6), rng.uniform(0.05, 0.25))
        #: The light of the episode: level and tint per channel, and a gradient across the frame.
        self.light = (rng.uniform(0.65, 1.3) * rng.uniform(0.8, 1.2, size=3)).astype(np.float32)
        self.light_direction = float(rng.uniform(0, 2 * np.pi))
        self.light_slope = float(rng.uniform(0.0, 0.7))
        self.camera = PhotometricCamera.randomised(rng)
        #: Per-frame draws (the camera's noise), in frame order.
        self.frame_rng = np.random.default_rng([episode_key, stable_hash("style frames")])
        self._looks: dict[str, Look] = {}
        self._backdrops: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._light_fields: dict[int, np.ndarray] = {}

    def look(self, name: str) -> Look:
        """``class_look`` with the hue turned anywhere on the circle, saturation and value scaled, and the texture
        and its period drawn anew, per (episode, class); sliced pieces keep their whole's colours."""
        look = self._looks.get(name)
        if look is None:
            base = name[:-len("Sliced")] if name.endswith("Sliced") else name
            plain = class_look(name)
            rng = np.random.default_rng([self.key, stable_hash("look", base)])
            shift, saturation, value = rng.uniform(0, 1), rng.uniform(0.35, 1.6), rng.uniform(0.55, 1.5)
            color, accent = (_shifted(colour, shift, saturation, value) for colour in (plain.color, plain.accent))
            texture = RANDOM_TEXTURES[int(rng.integers(len(RANDOM_TEXTURES)))]
            divisor = int(rng.integers(3, 10))
            if name != base:
                accent = _hsv_rgb(rng.uniform(0, 1), rng.uniform(0.05, 0.5), rng.uniform(0.7, 1.0))
                texture, divisor = plain.texture, plain.period_divisor
            look = self._looks[name] = Look(color, accent, plain.shape, texture, plain.aspect, plain.scale, divisor)
        return look

    def backdrop(self, image: np.ndarray, view: PlaceView, horizon: int) -> None:
        size = image.shape[0]
        wall, floor = self._backdrops.get((view.key, size)) or self._draw_backdrop(view, size)
        image[:horizon] = wall[:horizon]
        image[horizon:] = floor[horizon:]

    def _draw_backdrop(self, view: PlaceView, size: int) -> tuple[np.ndarray, np.ndarray]:
        """The wall and the floor of the view at ``view`` (size x size each, patterned), the wall with clutter."""
        rng = np.random.default_rng([self.key, view.key, stable_hash("backdrop")])
        surfaces = []
        for value_range in ((0.3, 0.95), (0.15, 0.75)):
            hue, saturation, value = rng.uniform(0, 1), rng.uniform(0.0, 0.7), rng.uniform(*value_range)
            base = np.uint8(_hsv_rgb(hue, saturation, value))
            contrast = rng.choice([-1, 1]) * rng.uniform(0.08, 0.3)
            other = np.uint8(_hsv_rgb(hue + rng.uniform(-0.1, 0.1), saturation, float(np.clip(value + contrast, 0, 1))))
            texture = RANDOM_TEXTURES[int(rng.integers(len(RANDOM_TEXTURES)))]
            pattern = _texture(texture, size, size, int(rng.integers(4, 17)), int(rng.integers(2**31)))
            surfaces.append(np.where(np.broadcast_to(pattern, (size, size))[..., None], other, base).astype(np.uint8))
        wall = surfaces[0]
        for _ in range(int(rng.integers(0, 5))):  # posters, windows, frames: no class of the vocabulary
            width, height = (rng.uniform(0.06, 0.28, size=2) * size).astype(int) + 2
            left, top = int(rng.uniform(0, size - width)), int(rng.uniform(0, 0.45) * size)
            colour = np.uint8(_hsv_rgb(rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.1, 1)))
            mask = _shape_mask(SHAPES[int(rng.integers(len(SHAPES)))], height, width)
            region = wall[top:top + height, left:left + width]
            region[mask[:region.shape[0], :region.shape[1]]] = colour
        self._backdrops[(view.key, size)] = wall, surfaces[1]
        return wall, surfaces[1]

    def finish(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        size = image.shape[0]
        field = self._light_fields.get(size)
        if field is None:
            along = np.linspace(-0.5, 0.5, size, dtype=np.float32)
            ramp = np.cos(self.light_direction) * along[None, :] + np.sin(self.light_direction) * along[:, None]
            field = self._light_fields[size] = (1.0 + self.light_slope * ramp)[..., None] * self.light
        return self.camera(_light(image, rng, field), self.frame_rng)


def scene_style(name: str, episode_key: int) -> SceneStyle:
    """The style ``name`` (one of ``SCENE_STYLES``) of the episode whose key is ``episode_key``."""
    if name == "plain":
        return PLAIN_STYLE
    if name == "randomised":
        return RandomisedStyle(episode_key)
    raise InvalidInput(f"unknown scene style {name!r}; expected one of {', '.join(SCENE_STYLES)}")


def style_metadata(name: str) -> dict[str, object]:
    """What a bag records of the scene style ``name``: the style, and the randomised style's version."""
    return {"scene_style": name, **({"style_version": RANDOMISED_STYLE_VERSION} if name == "randomised" else {})}


def _shifted(colour: tuple[int, int, int], hue_shift: float, saturation: float,
             value: float) -> tuple[int, int, int]:
    """``colour`` with its hue turned by ``hue_shift`` (of a turn), saturation and value scaled (clipped)."""
    hue, sat, val = cv2.cvtColor(np.uint8([[colour]]), cv2.COLOR_RGB2HSV)[0, 0] / np.array([180.0, 255.0, 255.0])
    return _hsv_rgb((hue + hue_shift) % 1, float(np.clip(sat * saturation, 0, 1)), float(np.clip(val * value, 0, 1)))

#: Detector noise: miss rates by the smaller side of a box (pixels), box jitter, false positives.
MISS_RATE_BY_SIDE = ((6, 0.95), (12, 0.5), (24, 0.15), (10**9, 0.05))
BOX_JITTER = 0.06
FALSE_POSITIVES_PER_FRAME = 0.3
WRONG_LABEL_RATE = 0.03


def detect(drawn: list[Drawn], size: int, rng: np.random.Generator, scene_labels: list[str]) -> list[dict]:
    """What a realistic detector returns for the drawn things: misses (mostly small ones), jittered
    boxes, scores, a few wrong labels and false positives from classes of the floor plan."""
    found = []
    for thing in drawn:
        x0, y0, x1, y1 = thing.box
        side = min(x1 - x0, y1 - y0)
        miss = next(rate for limit, rate in MISS_RATE_BY_SIDE if side < limit)
        if rng.random() < miss:
            continue
        label = thing.label
        if scene_labels and rng.random() < WRONG_LABEL_RATE:
            label = scene_labels[int(rng.integers(len(scene_labels)))]
        jitter = rng.normal(0, BOX_JITTER, size=4) * np.array([x1 - x0, y1 - y0, x1 - x0, y1 - y0])
        found.append(_detection(label, float(np.clip(rng.normal(0.85, 0.08), 0.3, 0.99)),
                                np.array(thing.box, float) + jitter, size))
    for _ in range(int(rng.poisson(FALSE_POSITIVES_PER_FRAME)) if scene_labels else 0):
        width, height = rng.uniform(0.05, 0.25, size=2) * size
        left, top = rng.uniform(0, size - width), rng.uniform(0, size - height)
        found.append(_detection(scene_labels[int(rng.integers(len(scene_labels)))],
                                float(rng.uniform(0.3, 0.6)), np.array([left, top, left + width, top + height]), size))
    return [d for d in found if d is not None]


def _detection(label: str, score: float, box: np.ndarray, size: int) -> dict | None:
    x0, y0, x1, y1 = (int(round(v)) for v in np.clip(box, 0, size))
    if x1 - x0 < 1 or y1 - y0 < 1:
        return None
    return {"label": label, "score": round(score, 3), "bbox": [x0, y0, x1, y1]}


def draw_boxes(image: np.ndarray, detections: list[dict]) -> np.ndarray:
    """A copy of ``image`` with the detection boxes and labels drawn (for pictures, not for the model)."""
    out = image.copy()
    for detection in detections:
        x0, y0, x1, y1 = detection["bbox"]
        cv2.rectangle(out, (x0, y0), (x1, y1), (255, 255, 0), 1)
        cv2.putText(out, detection["label"], (x0 + 1, max(y0 - 2, 8)), cv2.FONT_HERSHEY_SIMPLEX, 0.3,
                    (255, 255, 0), 1, cv2.LINE_AA)
    return out
