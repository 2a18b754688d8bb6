"""The three heads' outputs: the one loss and the one logits-to-sub-goal decoder, shared by training,
evaluation and the planner; and the training-only task heads' fields and loss (``aux_task_weight``).

The decoders take numpy arrays (the planner's logits; torch CPU tensors too) and import no torch: the
onnxruntime planner runs without it. The losses import torch where they run."""

from __future__ import annotations

from collections.abc import Collection, Mapping
from itertools import product
from typing import TYPE_CHECKING

import numpy as np

from hapfi_ros.subgoal import SubGoal
from hapfi_ros.vocab import ACTIONS, OBJECTS, RECEPTACLES, TASK_TYPES

if TYPE_CHECKING:
    from torch import Tensor

HEADS: tuple[str, ...] = ("action", "object", "receptacle")
#: The task heads' fields (ALFRED's ``task_type`` and ``pddl_params``) and their classes: the task types, the
#: object classes (``empty`` where a task has no such argument) for the four targets, false/true for sliced.
TASK_FIELDS: dict[str, int] = {"task_type": len(TASK_TYPES), "object_target": len(OBJECTS),
                               "parent_target": len(OBJECTS), "mrecep_target": len(OBJECTS),
                               "toggle_target": len(OBJECTS), "object_sliced": 2}
#: Classes per head combined into the candidates of ``decode_avoiding`` (3 -> 27 sub-goals).
CANDIDATES_PER_HEAD = 3


def subgoal_loss(logits: Mapping[str, Tensor], targets: Tensor, normaliser: float | None = None,
                 weights: Tensor | None = None) -> Tensor:
    """Sum over steps of the mean of the three cross-entropies (times each step's weight), over ``normaliser``.

    logits (N, n_classes) per head; targets (N, 3) class indices (action, object, receptacle); weights (N,).
    ``normaliser`` defaults to N (the mean over the steps); the trainer passes the global batch's steps per process.
    """
    import torch.nn.functional as functional

    if normaliser is None:
        normaliser = targets.shape[0]
    losses = [functional.cross_entropy(logits[name], targets[:, column], reduction="none")
              for column, name in enumerate(HEADS)]
    per_step = sum(losses)
    if weights is not None:
        per_step = per_step * weights
    return per_step.sum() / (float(len(HEADS)) * normaliser)


def task_loss(logits: Mapping[str, Tensor], targets: Tensor, episode_of_step: Tensor,
              normaliser: float | None = None) -> Tensor:
    """The task heads' loss on the scale of ``subgoal_loss``: each episode's mean cross-entropy over the
    ``TASK_FIELDS``, counted once per step of the episode, summed over ``normaliser`` (default: the steps).

    logits (E, n_classes) per field; targets (E, len(TASK_FIELDS)) class indices; episode_of_step (N,).
    """
    import torch.nn.functional as functional

    if normaliser is None:
        normaliser = episode_of_step.shape[0]
    per_episode = sum(functional.cross_entropy(logits[name], targets[:, column], reduction="none")
                      for column, name in enumerate(TASK_FIELDS))
    return per_episode[episode_of_step].sum() / (float(len(TASK_FIELDS)) * normaliser)


def decode(logits: Mapping[str, np.ndarray | Tensor]) -> list[SubGoal]:
    """The sub-goal of each row of the logits (N, n_classes) per head: every head's argmax."""
    actions, objects, receptacles = (logits[name].argmax(-1).tolist() for name in HEADS)
    return [SubGoal(ACTIONS[a], OBJECTS[o], RECEPTACLES[r])
            for a, o, r in zip(actions, objects, receptacles, strict=True)]


def subgoal_of(indices: tuple[int, int, int]) -> SubGoal:
    """The sub-goal of class indices (action, object, receptacle)."""
    action, object_, receptacle = indices
    return SubGoal(ACTIONS[action], OBJECTS[object_], RECEPTACLES[receptacle])


def log_softmax(logits: np.ndarray) -> np.ndarray:
    """log softmax over the last axis, in float32 as the model's logits."""
    logits = np.asarray(logits, dtype=np.float32)
    shifted = logits - logits.max(-1, keepdims=True)
    return shifted - np.log(np.exp(shifted).sum(-1, keepdims=True))


def ranked_candidates(logits: Mapping[str, np.ndarray], top: int = CANDIDATES_PER_HEAD) -> list[tuple[int, int, int]]:
    """One row's logits (n_classes,) per head: the top-``top`` classes of every head combined, as class indices,
    the most probable first (summed log-softmax; ties keep the heads' own order, and a head's tied classes the
    lower index first)."""
    heads = []
    for name in HEADS:
        values = log_softmax(logits[name])
        best = np.argsort(-values, kind="stable")[:top]
        heads.append(list(zip(values[best].tolist(), best.tolist(), strict=True)))
    ranked = sorted(product(*heads), key=lambda triple: -sum(value for value, _ in triple))
    return [tuple(index for _, index in triple) for triple in ranked]


def decode_avoiding(logits: Mapping[str, np.ndarray], refused: Collection[SubGoal]) -> SubGoal:
    """One row's sub-goal that is not in ``refused``: ``decode`` when nothing is refused, else the most probable
    of ``ranked_candidates`` not refused (the most probable of them if all are)."""
    if not refused:
        return decode({name: value[None] for name, value in logits.items()})[0]
    candidates = [subgoal_of(indices) for indices in ranked_candidates(logits)]
    return next((subgoal for subgoal in candidates if subgoal not in refused), candidates[0])
