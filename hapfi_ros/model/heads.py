"""The three heads' outputs: the one loss and the one logits-to-sub-goal decoder, shared by training,
evaluation and the planner."""

from __future__ import annotations

from collections.abc import Mapping

import torch.nn.functional as functional
from torch import Tensor

from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import ACTIONS, OBJECTS, RECEPTACLES

HEADS: tuple[str, ...] = ("action", "object", "receptacle")


def subgoal_loss(logits: Mapping[str, Tensor], targets: Tensor, normaliser: float | None = None,
                 weights: Tensor | None = None) -> Tensor:
    """Sum over steps of the mean of the three cross-entropies (times each step's weight), over ``normaliser``.

    logits (N, n_classes) per head; targets (N, 3) class indices (action, object, receptacle); weights (N,).
    ``normaliser`` defaults to N (the mean over the steps); the trainer passes the global batch's steps per process.
    """
    if normaliser is None:
        normaliser = targets.shape[0]
    losses = [functional.cross_entropy(logits[name], targets[:, column], reduction="none")
              for column, name in enumerate(HEADS)]
    per_step = sum(losses)
    if weights is not None:
        per_step = per_step * weights
    return per_step.sum() / (float(len(HEADS)) * normaliser)


def decode(logits: Mapping[str, Tensor]) -> list[SubGoal]:
    """The sub-goal of each row of the logits (N, n_classes) per head: every head's argmax."""
    actions, objects, receptacles = (logits[name].argmax(-1).tolist() for name in HEADS)
    return [SubGoal(ACTIONS[a], OBJECTS[o], RECEPTACLES[r])
            for a, o, r in zip(actions, objects, receptacles, strict=True)]

