"""Pretraining HAPFI's RGB ViT on rendered frames of ALFRED train, with labels the renderer knows for free.

The paper's RGB encoder is a pretrained ViT; no ImageNet weights can be had here, so the project's
ViT learns, grounding-style, what a planner needs to read from a frame (``render.frame_labels``):
which class lies at each patch (the 14 x 14 grid the planner attends over), which classes are in
view, the receptacle in front, the object in hand (or none), and whether the receptacle in front is
open or on. The global labels are read from the *mean* of the patch tokens, as HAPFI pools them.
Frames come from train trajectories outside the train hold-out; the hold-out's frames measure each
label's accuracy. Frames are rendered at the model's size and at 300 px (resized as the planner
resizes camera images), half each, so the encoder sees both.

Against the renderer's exact colours (issue 27): ``scene_style`` renders the training frames plain,
randomised (``render.RandomisedStyle``: per episode class colours and textures, walls, floors, clutter,
light and a ``PhotometricCamera.randomised``) or mixed (a seeded half randomised); the labels are the
same in every style. ``augment`` adds photometric augmentation per frame and per epoch on top
(``photometric_jitter``: white balance, gamma, saturation or monochrome, contrast, brightness, blur,
sensor noise), so a frame seen again in a later epoch looks different. The hold-out is rendered twice,
plain and randomised (the same episodes, worlds and labels), and every epoch reports the accuracies on
both. ``compare`` scores other encoders on the same frames with the same code: each encoder (this run's
too) frozen, fresh heads trained for ``probe_epochs`` on the same training frames without augmentation
(a linear probe), then ``label_accuracies`` on both hold-outs.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from hapfi_ros.alfred.render import LABEL_GRID, RENDER_VERSION
from hapfi_ros.alfred.synth import Appearance, load_scene_objects, render_episode
from hapfi_ros.alfred.trajectories import Episode, load_episodes
from hapfi_ros.cameras import DEFAULT_SCENE_STYLE
from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.model.config import preset_config
from hapfi_ros.model.encoders import RGBEncoder
from hapfi_ros.model.inputs import image_input
from hapfi_ros.model.transformer import save_vit_folder
from hapfi_ros.training.dataset import episode_scene_styles
from hapfi_ros.training.holdout import in_holdout
from hapfi_ros.vocab import OBJECTS

#: The labels, each with its accuracy measure on the hold-out.
LABELS: tuple[str, ...] = ("patch_classes", "in_view", "place", "held", "place_open", "place_on")
CAMERA_SIZE = 300
#: The styles the hold-out is rendered in, each scored after every epoch (``holdout`` is the plain one's).
HOLDOUT_STYLES = ("plain", "randomised")
#: Share of the frames of a batch that ``photometric_jitter`` changes (the rest stay as rendered).
JITTER_SHARE = 0.8


@dataclass
class PretrainOptions:
    """Everything ``hapfi pretrain-vit`` takes."""

    alfred_dir: str
    out: str
    episodes: int = 5000          # train annotations rendered (drawn at random with the seed)
    holdout_episodes: int = 300   # hold-out annotations rendered for the label accuracies
    epochs: int = 3
    batch_size: int = 128
    lr: float = 1e-3
    failure_rate: float = 0.5     # rendered episodes with a dropped object or a wrong navigation
    seed: int = 0
    holdout_fraction: float = 0.05  # the train hold-out of hapfi train (in_holdout)
    overrides: str = ""           # JSON object of HAPFIConfig overrides for the ViT's sizes
    scene_style: str = DEFAULT_SCENE_STYLE  # training frames: plain, randomised or mixed (episode_scene_styles)
    augment: bool = False         # photometric_jitter of every batch
    compare: tuple[str, ...] = ()  # ViT folders scored as this run by a linear probe (module docstring)
    probe_epochs: int = 1         # epochs of each probe's heads
    progress: bool = True


@dataclass
class Frames:
    """Rendered frames at the model's size and their labels (stacked)."""

    images: np.ndarray        # (N, S, S, 3) uint8
    patch_classes: np.ndarray  # (N, 14, 14) int64
    in_view: np.ndarray        # (N, n_objects) bool
    place: np.ndarray          # (N,) int64
    held: np.ndarray           # (N,) int64
    place_open: np.ndarray     # (N,) bool
    place_on: np.ndarray       # (N,) bool

    def __len__(self) -> int:
        return len(self.place)

    def batch(self, index: np.ndarray) -> dict[str, Tensor]:
        rgb = torch.from_numpy(self.images[index]).permute(0, 3, 1, 2).float().div_(255.0)
        return {"rgb": rgb, **{name: torch.from_numpy(getattr(self, name)[index]) for name in LABELS}}


def render_frames(episodes: list[Episode], image_size: int, failure_rate: float, seed: int,
                  progress: bool, description: str, styles: list[str] | None = None) -> Frames:
    """Every frame of every episode, rendered at ``image_size`` (even episodes) or 300 px (odd), in its scene style
    (``styles``, one per episode; default plain), with labels."""
    scene_objects = load_scene_objects()
    styles = styles or [DEFAULT_SCENE_STYLE] * len(episodes)
    images, labels = [], {name: [] for name in LABELS}
    for number, episode in enumerate(tqdm(episodes, desc=description, unit="episode", disable=not progress)):
        size = image_size if number % 2 == 0 else CAMERA_SIZE
        rendered = render_episode(episode, seed=seed * 1_000_003 + number, size=size, failure_rate=failure_rate,
                                  scene_objects=scene_objects, appearance=Appearance(scene_style=styles[number]))
        for step in rendered.steps:
            image = step.image
            if size != image_size:
                image = np.round(image_input(image, image_size) * 255.0).astype(np.uint8).transpose(1, 2, 0)
            images.append(image)
            in_view = np.zeros(len(OBJECTS), bool)
            in_view[step.labels["in_view"]] = True
            labels["in_view"].append(in_view)
            for name in ("patch_classes", "place", "held", "place_open", "place_on"):
                labels[name].append(step.labels[name])
    return Frames(np.stack(images), **{name: np.stack(values) if name in ("patch_classes", "in_view")
                                       else np.array(values) for name, values in labels.items()})


def photometric_jitter(rgb: Tensor, generator: torch.Generator) -> Tensor:
    """Photometric augmentation of a batch (N, 3, S, S) in [0, 1], drawn per frame from ``generator``; a share
    ``JITTER_SHARE`` of the frames changed, in a camera's order: white balance (channel gains 0.8 to 1.25),
    gamma (0.6 to 1.7), saturation (0.4 to 1.6; monochrome in 10 %), contrast about the frame's mean (0.6 to
    1.4), brightness (-0.15 to 0.15), a 3 x 3 blur (25 %), sensor noise (sigma 0 to 0.05)."""
    count = rgb.shape[0]

    def uniform(low: float, high: float, channels: int = 1) -> Tensor:
        return low + (high - low) * torch.rand(count, channels, 1, 1, generator=generator)

    def chance(share: float) -> Tensor:
        return (torch.rand(count, 1, 1, 1, generator=generator) < share).float()

    out = (rgb * uniform(0.8, 1.25, 3)).clamp(0.0, 1.0) ** torch.exp(uniform(math.log(0.6), math.log(1.7)))
    grey = (out * torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)).sum(1, keepdim=True)
    out = grey + (out - grey) * uniform(0.4, 1.6) * (1.0 - chance(0.1))
    mean = out.mean((1, 2, 3), keepdim=True)
    out = (out - mean) * uniform(0.6, 1.4) + mean + uniform(-0.15, 0.15)
    blurred = chance(0.25)
    out = blurred * F.avg_pool2d(out, 3, 1, 1, count_include_pad=False) + (1.0 - blurred) * out
    out = out + torch.randn(out.shape, generator=generator) * uniform(0.0, 0.05)
    changed = chance(JITTER_SHARE)
    return (changed * out + (1.0 - changed) * rgb).clamp(0.0, 1.0)


class FramePretrainer(nn.Module):
    """HAPFI's RGB encoder with one pretraining head per label (heads are dropped after pretraining)."""

    def __init__(self, encoder: RGBEncoder):
        super().__init__()
        self.encoder = encoder
        width, classes = encoder.vit.config.hidden_size, len(OBJECTS)
        self.patch_head = nn.Linear(width, classes)
        self.heads = nn.ModuleDict({"in_view": nn.Linear(width, classes), "place": nn.Linear(width, classes),
                                    "held": nn.Linear(width, classes), "states": nn.Linear(width, 2)})

    def forward(self, rgb: Tensor) -> dict[str, Tensor]:
        tokens = self.encoder(rgb)                                         # (N, P, D), as HAPFI encodes O_k
        pooled = tokens.mean(1)                                            # (N, D), as HAPFI pools V
        return {"patch_classes": self.patch_head(tokens), **{name: head(pooled) for name, head in self.heads.items()}}


def pretrain_loss(outputs: dict[str, Tensor], batch: dict[str, Tensor]) -> Tensor:
    states = torch.stack([batch["place_open"], batch["place_on"]], -1).float()
    return (F.cross_entropy(outputs["patch_classes"].flatten(0, 1), batch["patch_classes"].flatten())
            + F.binary_cross_entropy_with_logits(outputs["in_view"], batch["in_view"].float()) * 20.0
            + F.cross_entropy(outputs["place"], batch["place"])
            + F.cross_entropy(outputs["held"], batch["held"])
            + F.binary_cross_entropy_with_logits(outputs["states"], states))


@torch.no_grad()
def label_accuracies(model: FramePretrainer, frames: Frames, batch_size: int = 256) -> dict[str, float]:
    """Per-label accuracy in % on ``frames``: patch classes per patch (and on non-empty patches), in-view
    classes as exact sets and per-class F1, place, held (and held where something is held), open, on."""
    model.eval()
    counts: dict[str, float] = {}

    def add(name: str, right: Tensor) -> None:
        counts[name] = counts.get(name, 0.0) + float(right.sum())
        counts[name + "#"] = counts.get(name + "#", 0.0) + right.numel()

    true_positive = predicted_positive = actual_positive = 0.0
    for start in range(0, len(frames), batch_size):
        batch = frames.batch(np.arange(start, min(start + batch_size, len(frames))))
        outputs = model(batch["rgb"])
        patches = outputs["patch_classes"].argmax(-1).view_as(batch["patch_classes"])
        add("patch_classes", patches == batch["patch_classes"])
        occupied = batch["patch_classes"] > 0
        add("patch_classes_objects", (patches == batch["patch_classes"])[occupied])
        in_view = outputs["in_view"] > 0
        add("in_view_exact", (in_view == batch["in_view"]).all(-1))
        true_positive += float((in_view & batch["in_view"]).sum())
        predicted_positive += float(in_view.sum())
        actual_positive += float(batch["in_view"].sum())
        add("place", outputs["place"].argmax(-1) == batch["place"])
        held = outputs["held"].argmax(-1)
        add("held", held == batch["held"])
        add("held_object", (held == batch["held"])[batch["held"] > 0])
        states = outputs["states"] > 0
        add("place_open", states[:, 0] == batch["place_open"])
        add("place_on", states[:, 1] == batch["place_on"])
    model.train()
    result = {name: 100.0 * counts[name] / max(counts[name + "#"], 1) for name in counts if not name.endswith("#")}
    result["in_view_f1"] = 100.0 * 2 * true_positive / max(predicted_positive + actual_positive, 1.0)
    return result


def fit(model: FramePretrainer, frames: Frames, options: PretrainOptions, epochs: int, augment: bool,
        description: str, after_epoch: Callable[[int, float], None] = lambda epoch, loss: None) -> None:
    """Train ``model``'s trainable parameters on ``frames``: AdamW, one-cycle learning rate peaking at ``lr``,
    batches shuffled per (seed, epoch), ``photometric_jitter`` with ``augment``; ``after_epoch(epoch, mean
    loss)`` after each epoch."""
    trainable = [parameter for parameter in model.parameters() if parameter.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=options.lr, weight_decay=0.01)
    updates = epochs * -(-len(frames) // options.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, options.lr, total_steps=updates, pct_start=0.05)
    for epoch in range(epochs):
        order = np.random.default_rng(options.seed * 7919 + epoch).permutation(len(frames))
        jitter = torch.Generator().manual_seed(options.seed * 7919 + epoch)
        loss_sum, batches = 0.0, 0
        bar = tqdm(range(0, len(order), options.batch_size), desc=f"{description} {epoch + 1}/{epochs}",
                   unit="batch", disable=not options.progress)
        for start in bar:
            batch = frames.batch(np.sort(order[start:start + options.batch_size]))
            if augment:
                batch["rgb"] = photometric_jitter(batch["rgb"], jitter)
            loss = pretrain_loss(model(batch["rgb"]), batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trainable, 1.0)
            optimizer.step()
            schedule.step()
            loss_sum, batches = loss_sum + loss.item(), batches + 1
            bar.set_postfix(loss=f"{loss_sum / batches:.3f}")
        after_epoch(epoch + 1, loss_sum / batches)


def holdout_accuracies(model: FramePretrainer, holdouts: dict[str, Frames]) -> dict[str, dict[str, float]]:
    """``label_accuracies`` on each hold-out (``HOLDOUT_STYLES``)."""
    return {style: label_accuracies(model, frames) for style, frames in holdouts.items()}


def describe(accuracies: dict[str, float]) -> str:
    return ", ".join(f"{name} {value:.1f}" for name, value in accuracies.items())


def probe(folder: str, config, train_frames: Frames, holdouts: dict[str, Frames],
          options: PretrainOptions) -> dict[str, dict[str, float]]:
    """A linear probe of the ViT in ``folder``: frozen, fresh heads trained ``probe_epochs`` on ``train_frames``
    (no augmentation), scored on each hold-out, so that encoders pretrained apart compare on the same frames."""
    torch.manual_seed(options.seed)
    frozen = replace(config, pretrained_vit=str(folder), freeze_rgb=True)
    model = FramePretrainer(RGBEncoder(frozen))
    fit(model, train_frames, options, options.probe_epochs, False, f"probe {folder}")
    accuracies = holdout_accuracies(model, holdouts)
    for style, values in accuracies.items():
        print(f"probe of {folder}, {style} hold-out: {describe(values)}")
    return accuracies


def pretrain_vit(options: PretrainOptions) -> dict:
    """Pretrain the RGB ViT; writes ``options.out`` as a ViT folder (``transformer.save_vit_folder``) with
    pretrain_log.jsonl, labels.json (hold-out accuracies, plain and randomised; the probes of ``compare``)
    and the options used."""
    torch.manual_seed(options.seed)
    overrides = read_json_object(options.overrides, "--overrides") if options.overrides else {}
    config = preset_config("small", "full", **{**overrides, "dropout": 0.0})  # dropout only slows this CPU down
    missing = [folder for folder in options.compare if not (Path(folder) / "config.json").is_file()]
    if missing:
        raise InvalidInput(f"--compare {missing[0]} is no ViT folder (no config.json)")
    if options.probe_epochs < 1:
        raise InvalidInput(f"--probe-epochs must be at least 1, got {options.probe_epochs}")
    episode_scene_styles(options.scene_style, 0, options.seed)  # a bad style fails before the data loads
    episodes = load_episodes(options.alfred_dir, "train", "location")
    if not episodes:
        raise InvalidInput(f"no train episodes in {options.alfred_dir}")
    rng = np.random.default_rng(options.seed)
    train_pool = [e for e in episodes if not in_holdout(e.episode_id, options.holdout_fraction)]
    holdout_pool = [e for e in episodes if in_holdout(e.episode_id, options.holdout_fraction)]
    if not train_pool or not holdout_pool or options.episodes < 1 or options.holdout_episodes < 1:
        raise InvalidInput(f"pretraining needs train episodes on both sides of the hold-out split "
                           f"({len(train_pool)} and {len(holdout_pool)} in {options.alfred_dir}) and "
                           "--episodes, --holdout-episodes of at least 1")
    chosen = [train_pool[i] for i in sorted(rng.choice(len(train_pool), min(options.episodes, len(train_pool)),
                                                       replace=False))]
    held_out = [holdout_pool[i] for i in sorted(rng.choice(len(holdout_pool),
                                                           min(options.holdout_episodes, len(holdout_pool)),
                                                           replace=False))]
    started = time.time()
    styles = episode_scene_styles(options.scene_style, len(chosen), options.seed)
    train_frames = render_frames(chosen, config.image_size, options.failure_rate, options.seed,
                                 options.progress, "render train", styles)
    holdouts = {style: render_frames(held_out, config.image_size, options.failure_rate, options.seed + 1,
                                     options.progress, f"render {style} hold-out", [style] * len(held_out))
                for style in HOLDOUT_STYLES}
    render_s = time.time() - started
    model = FramePretrainer(RGBEncoder(config))
    vit = model.encoder.vit
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "pretrain_log.jsonl"
    log_path.unlink(missing_ok=True)
    print(f"pretraining the RGB ViT ({sum(p.numel() for p in vit.parameters()) / 1e6:.2f} M parameters) on "
          f"{len(train_frames)} frames of {len(chosen)} train episodes ({styles.count('randomised')} randomised"
          f"{', augmented' if options.augment else ''}); hold-out {len(holdouts['plain'])} frames of "
          f"{len(held_out)} episodes, plain and randomised (rendered in {render_s:.0f} s)")
    train_started = time.time()
    last: dict[str, dict[str, float]] = {}

    def after_epoch(epoch: int, loss: float) -> None:
        last.update(holdout_accuracies(model, holdouts))
        record = {"epoch": epoch, "train_loss": loss, "elapsed_s": time.time() - train_started,
                  "holdout": last["plain"], "holdout_randomised": last["randomised"]}
        with log_path.open("a") as log:
            log.write(json.dumps(record) + "\n")
        print(f"epoch {epoch}: loss {loss:.4f}; plain hold-out {describe(last['plain'])}; "
              f"randomised hold-out {describe(last['randomised'])}")

    fit(model, train_frames, options, options.epochs, options.augment, "epoch", after_epoch)
    train_s = time.time() - train_started
    save_vit_folder(vit, out)
    summary = {"options": asdict(options), "render_version": RENDER_VERSION, "label_grid": LABEL_GRID,
               "train_frames": len(train_frames), "randomised_train_episodes": styles.count("randomised"),
               "holdout_frames": len(holdouts["plain"]), "render_s": render_s, "train_s": train_s,
               "holdout": last["plain"], "holdout_randomised": last["randomised"]}
    if options.compare:
        probe_started = time.time()
        summary["comparison"] = {folder: probe(folder, config, train_frames, holdouts, options)
                                 for folder in (str(out), *options.compare)}
        summary["probe_s"] = time.time() - probe_started
    (out / "labels.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
