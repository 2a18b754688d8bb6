"""Fitting a row's frame check (``model.frame_check.FrameCheck``): the row's frozen RGB encoder, its own frames
against another episode's frames with its detections, on ALFRED train outside the hold-out; the threshold the
share of own hold-out frames it may withdraw (through the renderer's frames and the selection camera)."""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as functional
from tqdm import tqdm

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.checkpoint import load_checkpoint, save_checkpoint
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.training.dataset import FrameDropout, FrameStore, image_batch
from hapfi_ros.training.holdout import HOLDOUT_FRACTION
from hapfi_ros.training.trainer import (
    SELECTION_CAMERA,
    SequenceSource,
    holdout_sources,
    run_episodes,
    selection_camera,
)

#: The report of a fit, written beside the checkpoint's files.
REPORT = "frame_check.json"


@dataclass
class FrameCheckOptions:
    """Everything ``hapfi frame-check`` takes."""

    checkpoint: str
    alfred_dir: str
    out: str
    episodes: int = 2500            # train episodes outside the hold-out, drawn with the seed
    epochs: int = 8
    batch_size: int = 128           # own frames per update (as many other episodes' frames beside them)
    lr: float = 1e-3
    false_alarm: float = 0.02       # share of the hold-out's own frames the threshold lets the check withdraw
    seed: int = 0
    frame_cache_dir: str = ""
    progress: bool = True


@dataclass
class Frames:
    """Cached frame inputs of a source: E^O (N, P, Dv) float16, box masks (N, S, S) uint8, episode (N,) int64."""

    rgb_embedding: torch.Tensor
    boxes: torch.Tensor
    episode: torch.Tensor

    @classmethod
    def of(cls, source: SequenceSource) -> Frames:
        sequences = source.cached
        episodes = [torch.full((len(sequence.subgoals),), index) for index, sequence in enumerate(sequences)]
        return cls(torch.cat([sequence.rgb_embedding for sequence in sequences]),
                   torch.cat([sequence.box_masks for sequence in sequences]), torch.cat(episodes))

    def __len__(self) -> int:
        return len(self.episode)


def other_episode_frames(episode: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Per frame, the index of a frame drawn from another episode: (N,) -> (N,)."""
    count = len(episode)
    picks = torch.randint(count, (count,), generator=generator)
    same = episode[picks] == episode
    picks[same] = (picks[same] + count // 2) % count
    return picks


@torch.no_grad()
def scores(model: HAPFI, rgb_embedding: torch.Tensor, boxes: torch.Tensor, batch: int = 512) -> torch.Tensor:
    """The frame check's logit of each frame: (N,)."""
    return torch.cat([model.frame_check.score(rgb_embedding[start:start + batch], boxes[start:start + batch].long())
                      for start in range(0, len(boxes), batch)])


def checked_model(model: HAPFI, seed: int = 0) -> HAPFI:
    """``model`` with a new frame check (initialised with ``seed``, threshold 0; one it had is dropped) and the
    black frame's E^O, its other weights copied."""
    config = dataclasses.replace(model.config, frame_check_threshold=0.0)
    torch.manual_seed(seed)
    checked = HAPFI(config, load_pretrained=False)
    weights = {name: tensor for name, tensor in model.state_dict().items() if not name.startswith("frame_check.")}
    missing, unexpected = checked.load_state_dict(weights, strict=False)
    if unexpected or any(not name.startswith("frame_check.") for name in missing):
        raise InvalidInput(f"cannot add a frame check to this checkpoint: {unexpected or missing}")
    with torch.no_grad():
        black = image_batch([np.zeros((config.image_size, config.image_size, 3), np.uint8)], config.image_size)
        checked.frame_check.blank.copy_(model.rgb(black)[0])
    return checked.eval()


def fit(model: HAPFI, frames: Frames, options: FrameCheckOptions) -> list[float]:
    """Train the frame check (binary cross-entropy, own frames 1, another episode's 0; AdamW, one-cycle);
    the mean loss of each epoch."""
    check = model.frame_check
    check.train()
    optimizer = torch.optim.AdamW(check.parameters(), lr=options.lr, weight_decay=0.01)
    per_epoch = len(frames) // options.batch_size
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, options.lr,
                                                   total_steps=max(1, options.epochs * per_epoch))
    generator = torch.Generator().manual_seed(options.seed)
    losses = []
    for epoch in range(options.epochs):
        order = torch.randperm(len(frames), generator=generator)
        others = other_episode_frames(frames.episode, generator)
        total = 0.0
        bar = tqdm(range(per_epoch), desc=f"frame check {epoch + 1}/{options.epochs}", unit="batch",
                   disable=not options.progress)
        for step in bar:
            own = order[step * options.batch_size:(step + 1) * options.batch_size]
            boxes = frames.boxes[own].long()
            logits = torch.cat([check.score(frames.rgb_embedding[own], boxes),
                                check.score(frames.rgb_embedding[others[own]], boxes)])
            labels = torch.cat([torch.ones(len(own)), torch.zeros(len(own))])
            loss = functional.binary_cross_entropy_with_logits(logits, labels)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            total += loss.item()
            bar.set_postfix(loss=f"{total / (step + 1):.3f}")
        losses.append(total / max(per_epoch, 1))
    check.eval()
    return losses


def withdrawn(model: HAPFI, holdouts: dict[str, Frames], own: dict[str, torch.Tensor], threshold: float,
              seed: int) -> dict[str, float]:
    """Share in % of hold-out frames the check withdraws: own frames per hold-out (their ``scores`` in ``own``),
    another episode's frames, and the frame dropout's noise frames, each with the frames' own detections."""
    generator = torch.Generator().manual_seed(seed)
    dropout = FrameDropout(1.0, seed, model.config.image_size)
    dropout.encode_with(model)
    shares = {}
    for name, frames in holdouts.items():
        shares[f"own, {name}"] = own[name]
        shares[f"another episode's, {name}"] = scores(
            model, frames.rgb_embedding[other_episode_frames(frames.episode, generator)], frames.boxes)
        picks = torch.randint(len(dropout.noise_embedding), (len(frames),), generator=generator)
        noise = dropout.noise_embedding[picks]
        shares[f"noise, {name}"] = scores(model, noise, frames.boxes)
    return {name: round(100.0 * float((values < threshold).float().mean()), 2) for name, values in shares.items()}


def fit_frame_check(options: FrameCheckOptions) -> dict:
    """Fit the frame check of ``options.checkpoint`` and write the checked checkpoint to ``options.out``."""
    if not 0.0 < options.false_alarm < 1.0:
        raise InvalidInput(f"--false-alarm must lie between 0 and 1, got {options.false_alarm}")
    started = time.perf_counter()
    model, tokenizer, metadata = load_checkpoint(options.checkpoint)
    checked = checked_model(model, options.seed)  # before rendering: the config refuses a row without a check
    config = checked.config
    training = metadata.get("training", {})
    failure_rate, scene_style = training.get("failure_rate", 0.8), training.get("scene_style", "mixed")
    train, holdout = run_episodes(options.alfred_dir, config.navigate_target, 0, 0, HOLDOUT_FRACTION)
    drawn = np.random.default_rng(options.seed).choice(len(train), min(options.episodes, len(train)), replace=False)
    store = FrameStore(options.frame_cache_dir) if options.frame_cache_dir else None
    source = SequenceSource([train[index] for index in sorted(drawn)], True, config.image_size, failure_rate,
                            checked, options.seed, options.progress, None, scene_style, store)
    plain, seen = holdout_sources(holdout, True, config.image_size, training.get("holdout_failure_rate", 0.5),
                                  selection_camera(SELECTION_CAMERA, True), checked, options.progress, scene_style,
                                  store=store)
    rendered = time.perf_counter() - started
    losses = fit(checked, Frames.of(source), options)
    holdouts = {"renderer's frames": Frames.of(plain), f"{seen.camera.name} camera": Frames.of(seen)}
    own = {name: scores(checked, frames.rgb_embedding, frames.boxes) for name, frames in holdouts.items()}
    threshold = round(float(torch.quantile(torch.cat(list(own.values())), options.false_alarm)), 4)
    config.frame_check_threshold = threshold
    report = {"threshold": threshold, "false_alarm": options.false_alarm, "train_episodes": len(drawn),
              "train_frames": sum(source.steps), "holdout_episodes": len(holdout),
              "epoch_losses": [round(loss, 4) for loss in losses],
              "withdrawn_percent": withdrawn(checked, holdouts, own, threshold, options.seed),
              "seconds": {"render_and_encode": round(rendered), "all": round(time.perf_counter() - started)},
              "options": dataclasses.asdict(options)}
    out = Path(options.out)
    save_checkpoint(out, checked, tokenizer, {**metadata, "frame_check": report})
    (out / REPORT).write_text(json.dumps(report, indent=2) + "\n")
    return report
