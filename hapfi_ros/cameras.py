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
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable
from dataclasses import dataclass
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
            noise = rng.standard_normal(out.shape, dtype=np.float32) * np.float32(self.noise_sigma)
            out = np.clip(out.astype(np.float32) + noise, 0, 255).astype(np.uint8)
        if self.monochrome:
            out = monochrome(out, rng)
        if self.jpeg_quality is not None:
            out = _jpeg(out, self.jpeg_quality)
        return out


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


#: The built-in cameras: each makes an episode's camera from the episode's generator.
CAMERAS: dict[str, Callable[[np.random.Generator], Camera]] = {
    "identity": lambda rng: identity,
    "randomised": PhotometricCamera.randomised,
    "monochrome": lambda rng: monochrome,
    "low-light": PhotometricCamera.low_light,
    "jpeg": PhotometricCamera.jpeg,
}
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


def camera_argument(spec: str) -> CameraSpec:
    """``resolve_camera`` as an argparse ``type`` (its message shown as argparse shows a bad value)."""
    try:
        return resolve_camera(spec)
    except InvalidInput as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_camera_arg(parser: argparse.ArgumentParser) -> None:
    """``--camera NAME|module:function``, as every producer of frames takes it (the value a ``CameraSpec``)."""
    parser.add_argument("--camera", type=camera_argument, default=DEFAULT_CAMERA, metavar="NAME|MODULE:FUNCTION",
                        help=CAMERA_HELP)
