"""Teacher-forced predictions for whole episodes: the batched forward that training and evaluation share."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.heads import decode
from hapfi_ros.model.tokenizer import trim_padding
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.training.dataset import Batch, StepSequence, make_batch

#: Steps per chunk of similar text length in ``batch_logits``.
CHUNK_STEPS = 64


def batch_logits(model: HAPFI, batch: Batch, history_length: int | None = None,
                 chunk_steps: int = CHUNK_STEPS, instruction: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Logits for every step of a batch of episodes; each frame encoded once, the instruction once per episode
    (or given, E^I (E, Ti, Dt) of ``encode_instruction``).

    The steps run through the fusion and language layers in chunks of ``chunk_steps`` of similar text
    length (instruction or sub-goal history, the longer), each trimmed to its own longest: padding
    changes no output, so this only saves the work on padding (about half of a batch's tokens).
    """
    config = model.config
    length = history_length or config.history_length
    steps = batch.episode_of_step
    if instruction is None:
        instruction = model.encode_instruction(batch.instruction_ids, batch.instruction_mask)  # (E, Ti, Dt)
    current = history = counts = None
    if config.uses_vision:
        current = model.encode_frames(batch.rgb, batch.boxes, batch.rgb_embedding)          # (N, P, Dv)
        if config.uses_visual_history:
            carried = ([None] * len(batch.steps_per_episode) if batch.carried is None
                       else batch.carried.split(batch.steps_per_episode))
            pairs = [HAPFI.history_means(chunk, length, flags)
                     for chunk, flags in zip(current.split(batch.steps_per_episode), carried, strict=True)]
            history = torch.cat([means for means, _ in pairs])
            counts = torch.cat([count for _, count in pairs])
    text_lengths = batch.instruction_mask.sum(1)[steps]                                      # (N,)
    if config.uses_subgoals:
        text_lengths = torch.maximum(text_lengths, batch.subgoal_mask.sum(1))
    order = torch.argsort(text_lengths, stable=True)
    parts = []
    for chunk in order.split(chunk_steps):
        episodes = steps[chunk]
        instruction_embedding, instruction_mask = trim_padding(instruction[episodes], batch.instruction_mask[episodes])
        subgoal_ids = subgoal_mask = None
        if config.uses_subgoals:
            subgoal_ids, subgoal_mask = trim_padding(batch.subgoal_ids[chunk], batch.subgoal_mask[chunk])
        logits = model(
            None, instruction_mask, subgoal_ids, subgoal_mask,
            current=None if current is None else current[chunk], history=None if history is None else history[chunk],
            history_count=None if counts is None else counts[chunk], instruction_embedding=instruction_embedding)
        parts.append(logits)
    inverse = torch.argsort(order)
    return {name: torch.cat([part[name] for part in parts])[inverse] for name in parts[0]}


class StepModel(torch.nn.Module):
    """``batch_logits`` as one module call, so DistributedDataParallel sees the whole forward; with task heads
    (training only) their logits per episode too (``HAPFI.task_logits``, keys ``heads.TASK_FIELDS``)."""

    def __init__(self, model: HAPFI):
        super().__init__()
        self.model = model

    def forward(self, batch: Batch) -> dict[str, torch.Tensor]:
        if self.model.task_heads is None:
            return batch_logits(self.model, batch)
        instruction = self.model.encode_instruction(batch.instruction_ids, batch.instruction_mask)
        return {**batch_logits(self.model, batch, instruction=instruction), **self.model.task_logits(instruction)}


@torch.no_grad()
def predict_sequences(model: HAPFI, tokenizer, sequences: Sequence[StepSequence], device: str = "cpu",
                      history_length: int | None = None) -> list[list[SubGoal]]:
    """Teacher-forced predictions for each step of each sequence."""
    was_training = model.training
    model.eval()
    batch = make_batch(sequences, model.config, tokenizer).to(device)
    predicted = decode(batch_logits(model, batch, history_length))
    model.train(was_training)
    out, start = [], 0
    for count in batch.steps_per_episode:
        out.append(predicted[start:start + count])
        start += count
    return out


class TeacherForcedCheckpoint:
    """A HAPFI checkpoint as the evaluator's ``TeacherForcedPlanner`` (teacher forcing, one episode a forward)."""

    def __init__(self, folder: str, device: str = "cpu", history_length: int | None = None):
        from hapfi_ros.model.checkpoint import load_checkpoint

        self.model, self.tokenizer, self.metadata = load_checkpoint(folder, device)
        self.device = device
        self.history_length = history_length

    @property
    def config(self):
        return self.model.config

    def predict_sequence(self, sequence: StepSequence) -> list[SubGoal]:
        return self.predict_sequences([sequence])[0]

    def predict_sequences(self, sequences: Sequence[StepSequence]) -> list[list[SubGoal]]:
        """Several episodes in one batched forward (the same predictions as one at a time)."""
        return predict_sequences(self.model, self.tokenizer, sequences, self.device, self.history_length)

    def predict_episode(self, episode) -> list[SubGoal]:
        from hapfi_ros.training.dataset import from_episode

        return self.predict_sequence(from_episode(episode))
