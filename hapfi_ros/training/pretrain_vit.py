"""Pretraining HAPFI's RGB ViT on rendered frames of ALFRED train, with labels the renderer knows for free.

The paper's RGB encoder is a pretrained ViT; no ImageNet weights can be had here, so the project's
ViT learns, grounding-style, what a planner needs to read from a frame (``render.frame_labels``):
which class lies at each patch (the 14 x 14 grid the planner attends over), which classes are in
view, the receptacle in front, the object in hand (or none), and whether the receptacle in front is
open or on. The global labels are read from the *mean* of the patch tokens, as HAPFI pools them.
Frames come from train trajectories outside the train hold-out; the hold-out's frames measure each
label's accuracy. Frames are rendered at the model's size and at 300 px (resized as the planner
resizes camera images), half each, so the encoder sees both.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from hapfi_ros.alfred.render import LABEL_GRID, RENDER_VERSION
from hapfi_ros.alfred.synth import load_scene_objects, render_episode
from hapfi_ros.alfred.trajectories import Episode, load_episodes
from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.model.config import preset_config
from hapfi_ros.model.encoders import RGBEncoder
from hapfi_ros.model.inputs import image_tensor
from hapfi_ros.training.holdout import in_holdout
from hapfi_ros.vocab import OBJECTS

#: The labels, each with its accuracy measure on the hold-out.
LABELS: tuple[str, ...] = ("patch_classes", "in_view", "place", "held", "place_open", "place_on")
CAMERA_SIZE = 300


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
                  progress: bool, description: str) -> Frames:
    """Every frame of every episode, rendered at ``image_size`` (even episodes) or 300 px (odd), with labels."""
    scene_objects = load_scene_objects()
    images, labels = [], {name: [] for name in LABELS}
    for number, episode in enumerate(tqdm(episodes, desc=description, unit="episode", disable=not progress)):
        size = image_size if number % 2 == 0 else CAMERA_SIZE
        rendered = render_episode(episode, seed=seed * 1_000_003 + number, size=size, failure_rate=failure_rate,
                                  scene_objects=scene_objects)
        for step in rendered.steps:
            image = step.image
            if size != image_size:
                image = (image_tensor(image, image_size) * 255.0).round().byte().permute(1, 2, 0).numpy()
            images.append(image)
            in_view = np.zeros(len(OBJECTS), bool)
            in_view[step.labels["in_view"]] = True
            labels["in_view"].append(in_view)
            for name in ("patch_classes", "place", "held", "place_open", "place_on"):
                labels[name].append(step.labels[name])
    return Frames(np.stack(images), **{name: np.stack(values) if name in ("patch_classes", "in_view")
                                       else np.array(values) for name, values in labels.items()})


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


def pretrain_vit(options: PretrainOptions) -> dict:
    """Pretrain the RGB ViT; writes ``options.out`` as a ``ViTModel.save_pretrained`` folder with
    pretrain_log.jsonl, labels.json (hold-out accuracies) and the options used."""
    torch.manual_seed(options.seed)
    overrides = read_json_object(options.overrides, "--overrides") if options.overrides else {}
    config = preset_config("small", "full", **{**overrides, "dropout": 0.0})  # dropout only slows this CPU down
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
    train_frames = render_frames(chosen, config.image_size, options.failure_rate, options.seed,
                                 options.progress, "render train")
    holdout_frames = render_frames(held_out, config.image_size, options.failure_rate, options.seed + 1,
                                   options.progress, "render hold-out")
    render_s = time.time() - started
    model = FramePretrainer(RGBEncoder(config))
    vit = model.encoder.vit
    optimizer = torch.optim.AdamW(model.parameters(), lr=options.lr, weight_decay=0.01)
    updates = options.epochs * -(-len(train_frames) // options.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, options.lr, total_steps=updates, pct_start=0.05)
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "pretrain_log.jsonl"
    log_path.unlink(missing_ok=True)
    print(f"pretraining the RGB ViT ({sum(p.numel() for p in vit.parameters()) / 1e6:.2f} M parameters) on "
          f"{len(train_frames)} frames of {len(chosen)} train episodes; hold-out {len(holdout_frames)} frames "
          f"of {len(held_out)} episodes (rendered in {render_s:.0f} s)")
    train_started = time.time()
    for epoch in range(options.epochs):
        order = np.random.default_rng(options.seed * 7919 + epoch).permutation(len(train_frames))
        loss_sum, batches = 0.0, 0
        bar = tqdm(range(0, len(order), options.batch_size), desc=f"epoch {epoch + 1}/{options.epochs}",
                   unit="batch", disable=not options.progress)
        for start in bar:
            batch = train_frames.batch(np.sort(order[start:start + options.batch_size]))
            loss = pretrain_loss(model(batch["rgb"]), batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            schedule.step()
            loss_sum, batches = loss_sum + loss.item(), batches + 1
            bar.set_postfix(loss=f"{loss_sum / batches:.3f}")
        accuracies = label_accuracies(model, holdout_frames)
        record = {"epoch": epoch + 1, "train_loss": loss_sum / batches, "elapsed_s": time.time() - train_started,
                  "holdout": accuracies}
        with log_path.open("a") as log:
            log.write(json.dumps(record) + "\n")
        print(f"epoch {epoch + 1}: loss {record['train_loss']:.4f}, hold-out "
              + ", ".join(f"{name} {value:.1f}" for name, value in accuracies.items()))
    vit.save_pretrained(out)
    summary = {"options": asdict(options), "render_version": RENDER_VERSION, "label_grid": LABEL_GRID,
               "train_frames": len(train_frames), "holdout_frames": len(holdout_frames), "render_s": render_s,
               "train_s": time.time() - train_started, "holdout": accuracies}
    (out / "labels.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
