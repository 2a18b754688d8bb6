"""Cameras: a transform of every frame before the planner sees it, the detections left as they are.

Every producer of frames (``hapfi synth``, ``hapfi rollout``, ``hapfi evaluate --bags``, ``alfred_sim``)
takes ``--camera NAME`` (one of ``CAMERAS``) or ``--camera package.module:function``: any importable
callable ``(image: uint8 H x W x 3 RGB, rng: numpy.random.Generator) -> uint8 H x W x 3``. Each episode
gets its own generator, derived by the caller from (seed, episode id) (``synth.camera_rng``) and used for
every frame of the episode in step order, so the same seed gives the same frames. A built-in draws its
parameters once per episode from that generator (``CameraSpec.for_episode``) and its per-frame noise
from it as frames come; a ``module:function`` is given the generator at every frame.

Built-ins:
- ``identity``: the frames as rendered (the same array back);
- ``randomised``: a photometric transform drawn per episode (``PhotometricCamera.randomised``): resolution
  down and up, blur, colour response (channel mixing, white balance, gamma, contrast, brightness),
  sensor noise, sometimes monochrome, sometimes JPEG artefacts;
- ``monochrome``: the luma in all three channels;
- ``low-light``: dark (a gain of 0.15 to 0.35 drawn per episode) with sensor noise;
- ``jpeg``: JPEG compression at a quality of 8 to 30 drawn per episode.
- ``heldout-lens``, ``heldout-sensor``: the held-out family (``HeldoutCamera``), for reports only: lens
  geometry and shading, and a sensor's own colour response, transforms that neither ``PhotometricCamera``
  nor the randomised scene style makes. No training or selection may see them: ``refuse_heldout`` is
  called wherever training or selection takes a camera.

The renderer's scene styles (``SCENE_STYLES``, ``--scene-style``; drawn by ``alfred.render``) are named here
beside the cameras, so that a command line takes both without loading the renderer.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Protocol

import numpy as np

from hapfi_ros.errors import InvalidInput


class Camera(Protocol):
    """A frame transform: ``(image uint8 H x W x 3 RGB, rng) -> uint8 H x W x 3``."""

    def __call__(self, image: np.ndarray, rng: np.random.Generator, /) -> np.ndarray: ...


def identity(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The frame as it is (no copy)."""
    return image


@dataclass(frozen=True)
class PhotometricCamera:
    """What a camera does to a frame, in the order a camera does it: optics and sensor resolution
    (``scale`` down and back up, ``blur_sigma``), colour response (``mixing`` of the channels, then per
    channel ``gains``, ``gamma``, ``contrast`` about mid grey and ``brightness``), sensor noise
    (``noise_sigma``, drawn per frame), ``monochrome``, and JPEG compression at ``jpeg_quality``."""

    scale: float = 1.0
    blur_sigma: float = 0.0
    mixing: tuple[tuple[float, float, float], ...] | None = None
    gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    contrast: float = 1.0
    brightness: float = 0.0
    noise_sigma: float = 0.0
    monochrome: bool = False
    jpeg_quality: int | None = None

    @classmethod
    def randomised(cls, rng: np.random.Generator) -> PhotometricCamera:
        """A camera drawn at random: mostly mild, now and then harsh (the ``randomised`` built-in)."""
        mixing = np.eye(3) + rng.normal(0.0, 0.08, size=(3, 3))
        mixing /= mixing.sum(axis=1, keepdims=True)
        return cls(
            scale=float(rng.uniform(0.3, 0.85)) if rng.random() < 0.35 else 1.0,
            blur_sigma=float(rng.uniform(0.4, 1.6)) if rng.random() < 0.4 else 0.0,
            mixing=tuple(tuple(float(v) for v in row) for row in mixing),
            gains=tuple(float(v) for v in rng.uniform(0.75, 1.25, size=3)),
            gamma=float(np.exp(rng.uniform(np.log(0.6), np.log(1.7)))),
            contrast=float(rng.uniform(0.6, 1.35)),
            brightness=float(rng.uniform(-35.0, 35.0)),
            noise_sigma=float(rng.uniform(0.0, 12.0)),
            monochrome=bool(rng.random() < 0.12),
            jpeg_quality=int(rng.integers(12, 75)) if rng.random() < 0.4 else None)

    @classmethod
    def low_light(cls, rng: np.random.Generator) -> PhotometricCamera:
        """A dark scene: a low gain and the noise of a sensor at high gain (the ``low-light`` built-in)."""
        gain = float(rng.uniform(0.15, 0.35))
        return cls(gains=(gain, gain, gain * float(rng.uniform(0.9, 1.15))), gamma=float(rng.uniform(1.0, 1.3)),
                   noise_sigma=float(rng.uniform(4.0, 10.0)))

    @classmethod
    def jpeg(cls, rng: np.random.Generator) -> PhotometricCamera:
        """Heavy JPEG compression (the ``jpeg`` built-in)."""
        return cls(jpeg_quality=int(rng.integers(8, 31)))

    def response_table(self) -> np.ndarray:
        """The per-channel colour response (gains, gamma, contrast, brightness) as a (1, 256, 3) lookup table."""
        levels = np.arange(256, dtype=np.float64)[:, None] * np.array(self.gains)
        levels = 255.0 * (np.clip(levels, 0.0, 255.0) / 255.0) ** self.gamma
        levels = (levels - 128.0) * self.contrast + 128.0 + self.brightness
        return np.clip(np.round(levels), 0, 255).astype(np.uint8)[None]

    def __call__(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        import cv2

        height, width = image.shape[:2]
        out = image
        if self.scale < 1.0:
            small = (max(4, round(width * self.scale)), max(4, round(height * self.scale)))
            out = cv2.resize(cv2.resize(out, small, interpolation=cv2.INTER_AREA), (width, height),
                             interpolation=cv2.INTER_LINEAR)
        if self.blur_sigma > 0.0:
            out = cv2.GaussianBlur(out, (0, 0), self.blur_sigma)
        if self.mixing is not None:
            out = cv2.transform(out, np.array(self.mixing, np.float32))
        out = cv2.LUT(out, self.response_table())
        if self.noise_sigma > 0.0:
            out = sensor_noise(out, self.noise_sigma, rng)
        if self.monochrome:
            out = monochrome(out, rng)
        if self.jpeg_quality is not None:
            out = _jpeg(out, self.jpeg_quality)
        return out


#: The standard deviation of the sum of two uniform bytes less 255 (a triangular stand-in for a Gaussian).
_TRIANGULAR_SD = float(np.sqrt(2 * (256**2 - 1) / 12))


def sensor_noise(image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """``image`` plus zero-mean noise of standard deviation ``sigma`` (levels) in every pixel and channel,
    drawn from ``rng`` as two random bytes per value (a triangular distribution: 5x faster than a normal)."""
    raw = np.frombuffer(rng.bytes(2 * image.size), np.uint8).reshape(2, *image.shape)
    scale = int(round(sigma / _TRIANGULAR_SD * 256))
    noise = ((raw[0].astype(np.int16) + raw[1] - 255) * scale + 128) >> 8
    return np.clip(image + noise, 0, 255).astype(np.uint8)


def monochrome(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The luma (ITU-R BT.601) in all three channels."""
    import cv2

    return cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    import cv2

    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return cv2.cvtColor(cv2.imdecode(encoded, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class HeldoutCamera:
    """The held-out camera family: what no training and no selection sees, so that a report on it measures a
    camera the planner was never fitted to. Lens (``heldout-lens``): radial ``distortion`` (k1 of r (1 + k1 r^2),
    r normalised to the half-diagonal; > 0 barrel, < 0 pincushion), lateral chromatic ``aberration`` (red
    magnified by 1 + a, blue by 1 - a) and ``vignetting`` (the share of light lost in the corners, as r^4).
    Sensor (``heldout-sensor``): a Bayer ``mosaic`` demosaiced (colour fringes at edges), a ``hue_rotation``
    (degrees about the grey axis) and split toning (``shadow_tint`` and ``highlight_tint`` levels added in
    proportion to darkness and brightness), a colour response that depends on a pixel's luma."""

    distortion: float = 0.0
    aberration: float = 0.0
    vignetting: float = 0.0
    mosaic: bool = False
    hue_rotation: float = 0.0
    shadow_tint: tuple[float, float, float] = (0.0, 0.0, 0.0)
    highlight_tint: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def lens(cls, rng: np.random.Generator) -> HeldoutCamera:
        """A wide or long lens of a cheap camera (the ``heldout-lens`` built-in)."""
        return cls(distortion=float(rng.choice([-1.0, 1.0]) * rng.uniform(0.06, 0.14)),
                   aberration=float(rng.uniform(0.004, 0.012)), vignetting=float(rng.uniform(0.3, 0.55)))

    @classmethod
    def sensor(cls, rng: np.random.Generator) -> HeldoutCamera:
        """Another maker's sensor and colour science (the ``heldout-sensor`` built-in)."""
        return cls(mosaic=True, hue_rotation=float(rng.choice([-1.0, 1.0]) * rng.uniform(20.0, 50.0)),
                   shadow_tint=tuple(float(v) for v in rng.uniform(-25.0, 25.0, size=3)),
                   highlight_tint=tuple(float(v) for v in rng.uniform(-25.0, 25.0, size=3)))

    def __call__(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        import cv2

        out = image
        if self.distortion or self.aberration:
            maps = _lens_maps(image.shape[0], image.shape[1], self.distortion, self.aberration)
            out = np.stack([cv2.remap(np.ascontiguousarray(out[..., channel]), *maps[channel], cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REFLECT) for channel in range(3)], axis=-1)
        if self.mosaic:
            bayer = np.zeros(out.shape[:2], np.uint8)
            bayer[0::2, 0::2], bayer[0::2, 1::2] = out[0::2, 0::2, 0], out[0::2, 1::2, 1]
            bayer[1::2, 0::2], bayer[1::2, 1::2] = out[1::2, 0::2, 1], out[1::2, 1::2, 2]
            out = cv2.cvtColor(bayer, cv2.COLOR_BayerBG2RGB)
        levels = out.astype(np.float32)
        if self.hue_rotation:
            levels = cv2.transform(levels, _hue_rotation(self.hue_rotation))
        if any(self.shadow_tint) or any(self.highlight_tint):
            luma = np.clip(levels.mean(axis=-1, keepdims=True) / 255.0, 0.0, 1.0)
            levels = levels + (1.0 - luma) * np.float32(self.shadow_tint) + luma * np.float32(self.highlight_tint)
        if self.vignetting:
            levels = levels * _vignette(image.shape[0], image.shape[1], self.vignetting)[..., None]
        return np.clip(np.round(levels), 0, 255).astype(np.uint8)


@lru_cache(maxsize=16)
def _lens_maps(height: int, width: int, distortion: float, aberration: float) -> tuple[tuple[np.ndarray, ...], ...]:
    """cv2.remap's (map_x, map_y) per channel: where each output pixel reads the scene, red magnified by
    1 + ``aberration``, blue by 1 - ``aberration``, all through the radial ``distortion``."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    centre_x, centre_y = (width - 1) / 2, (height - 1) / 2
    dx, dy = xs - centre_x, ys - centre_y
    radial = 1.0 + distortion * (dx ** 2 + dy ** 2) / (centre_x ** 2 + centre_y ** 2 + 1e-6)
    return tuple((np.float32(centre_x + dx * radial * scale), np.float32(centre_y + dy * radial * scale))
                 for scale in (1.0 + aberration, 1.0, 1.0 - aberration))


@lru_cache(maxsize=16)
def _vignette(height: int, width: int, strength: float) -> np.ndarray:
    """The light reaching each pixel: 1 at the centre, 1 - ``strength`` in the corners (falling as r^4)."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    centre_x, centre_y = (width - 1) / 2, (height - 1) / 2
    r2 = ((xs - centre_x) ** 2 + (ys - centre_y) ** 2) / (centre_x ** 2 + centre_y ** 2 + 1e-6)
    return np.float32(1.0 - strength * r2 ** 2)


def _hue_rotation(degrees: float) -> np.ndarray:
    """The 3 x 3 matrix that turns RGB colours by ``degrees`` about the grey axis (greys stay grey)."""
    angle = np.deg2rad(degrees)
    axis = np.full(3, 1 / np.sqrt(3))
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.cos(angle) * np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * np.outer(axis, axis)
    return rotation.astype(np.float32)


#: The built-in cameras: each makes an episode's camera from the episode's generator.
CAMERAS: dict[str, Callable[[np.random.Generator], Camera]] = {
    "identity": lambda rng: identity,
    "randomised": PhotometricCamera.randomised,
    "monochrome": lambda rng: monochrome,
    "low-light": PhotometricCamera.low_light,
    "jpeg": PhotometricCamera.jpeg,
    "heldout-lens": HeldoutCamera.lens,
    "heldout-sensor": HeldoutCamera.sensor,
}
#: The held-out family's names: for reports only (``refuse_heldout``).
HELDOUT_CAMERAS = tuple(name for name in CAMERAS if name.startswith("heldout-"))
DEFAULT_CAMERA = "identity"
CAMERA_HELP = (f"what the camera does to every frame before the planner sees it (detections unchanged): a "
               f"built-in ({', '.join(CAMERAS)}) or package.module:function, a callable (image: uint8 HxWx3 RGB, "
               f"rng: numpy.random.Generator) -> uint8 HxWx3, given one generator per episode drawn from "
               f"(seed, episode); default {DEFAULT_CAMERA}")


@dataclass
class EpisodeCamera:
    """The camera of one episode: ``transform`` applied to each frame with the episode's ``rng``, its output checked."""

    name: str
    transform: Camera
    rng: np.random.Generator

    def __call__(self, image: np.ndarray) -> np.ndarray:
        out = self.transform(image, self.rng)
        if not isinstance(out, np.ndarray) or out.dtype != np.uint8 or out.shape != image.shape:
            got = f"{out.dtype} array of shape {out.shape}" if isinstance(out, np.ndarray) else type(out).__name__
            raise InvalidInput(f"camera {self.name!r} must return a uint8 array of the frame's shape {image.shape}, "
                               f"got a {got}")
        return out


@dataclass(frozen=True)
class CameraSpec:
    """A resolved ``--camera``: its name as given and what makes an episode's camera."""

    name: str
    make: Callable[[np.random.Generator], Camera]

    @property
    def is_identity(self) -> bool:
        return self.name == "identity"

    def for_episode(self, rng: np.random.Generator) -> EpisodeCamera:
        """The camera of an episode whose generator is ``rng`` (a built-in draws its parameters from it now)."""
        return EpisodeCamera(self.name, self.make(rng), rng)


#: The frames as drawn.
IDENTITY_CAMERA = CameraSpec(DEFAULT_CAMERA, CAMERAS[DEFAULT_CAMERA])


def resolve_camera(spec: str) -> CameraSpec:
    """A built-in camera's name or ``package.module:function``, checked on a test frame; a clear error otherwise."""
    if spec in CAMERAS:
        return CameraSpec(spec, CAMERAS[spec])
    choices = f"the built-in cameras are {', '.join(CAMERAS)}; or give package.module:function"
    module_name, colon, attribute = spec.partition(":")
    if not colon or not module_name or not attribute:
        raise InvalidInput(f"unknown camera {spec!r}: {choices}")
    try:
        target: object = importlib.import_module(module_name)
    except ImportError as error:
        raise InvalidInput(f"camera {spec!r}: cannot import {module_name!r} ({error}); {choices}") from None
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise InvalidInput(f"camera {spec!r}: {module_name!r} has no {attribute!r}; {choices}")
        target = getattr(target, part)
    if not callable(target):
        raise InvalidInput(f"camera {spec!r}: {attribute!r} is a {type(target).__name__}, not a callable "
                           "(image, rng) -> image")
    camera = CameraSpec(spec, lambda rng: target)
    probe = np.tile(np.linspace(0, 255, 32, dtype=np.uint8)[:, None, None], (1, 24, 3))
    try:
        camera.for_episode(np.random.default_rng(0))(probe)
    except InvalidInput:
        raise
    except Exception as error:
        raise InvalidInput(f"camera {spec!r} fails on a 32x24 test frame: {type(error).__name__}: {error}") from None
    return camera


def is_heldout(camera: CameraSpec) -> bool:
    """Whether ``camera`` is of the held-out family: a ``heldout-*`` built-in, or a ``module:function`` whose
    episode cameras are ``HeldoutCamera`` ones."""
    return camera.name in HELDOUT_CAMERAS or isinstance(camera.make(np.random.default_rng(0)), HeldoutCamera)


def refuse_heldout(camera: CameraSpec, purpose: str) -> CameraSpec:
    """``camera``, unless it is of the held-out family: then a clear error, since no training and no selection
    may see those cameras (``purpose`` says which code path asked)."""
    if is_heldout(camera):
        raise InvalidInput(f"camera {camera.name!r} is of the held-out family ({', '.join(HELDOUT_CAMERAS)}), "
                           f"kept out of every training and selection: {purpose} cannot use it; use it only to "
                           "report (hapfi evaluate --bags / hapfi rollout --camera, benchmarks/cameras.py)")
    return camera


def camera_argument(spec: str) -> CameraSpec:
    """``resolve_camera`` as an argparse ``type`` (its message shown as argparse shows a bad value)."""
    try:
        return resolve_camera(spec)
    except InvalidInput as error:
        raise argparse.ArgumentTypeError(str(error)) from None


#: How the renderer can draw a scene (``render.scene_style``).
SCENE_STYLES = ("plain", "randomised")
#: Plain until the shipped rows are retrained on randomised scenes.
DEFAULT_SCENE_STYLE = "plain"
#: What training renders (``hapfi train`` / ``pretrain-vit --scene-style``): a style, or ``mixed``, a seeded half
#: of the episodes randomised and the rest plain (``training.dataset.episode_scene_styles``).
MIXED_SCENE_STYLE = "mixed"
TRAINING_SCENE_STYLES = (*SCENE_STYLES, MIXED_SCENE_STYLE)


def add_scene_style_arg(parser: argparse.ArgumentParser) -> None:
    """``--scene-style``, as every command that renders scenes takes it."""
    parser.add_argument("--scene-style", choices=SCENE_STYLES, default=DEFAULT_SCENE_STYLE,
                        help="how scenes are drawn: plain (every class one look everywhere, what the shipped "
                             "checkpoints were trained on) or randomised (domain randomisation per episode: class "
                             "colours and textures, walls, floors, clutter, light and camera drawn anew, no class "
                             f"of a fixed colour; boxes and detections as plain); default {DEFAULT_SCENE_STYLE}")


def add_camera_arg(parser: argparse.ArgumentParser) -> None:
    """``--camera NAME|module:function``, as every producer of frames takes it (the value a ``CameraSpec``)."""
    parser.add_argument("--camera", type=camera_argument, default=DEFAULT_CAMERA, metavar="NAME|MODULE:FUNCTION",
                        help=CAMERA_HELP)
