"""Streaming HAPFI inference, E.T.-style ``reset()`` / ``step()``, with cached per-frame embeddings.

Each frame used for a step is encoded once, when it is the current frame O_n, and its embedding is
kept: it is part of O_<n for the next l steps. A step therefore costs one frame's encoding whatever
l is (E.T. re-encodes its whole history every step). The instruction is encoded once per episode.
The step itself runs on an engine (``engines``: torch, or ONNX Runtime on the exported graphs); everything
around it (tokenising, the history text, the history buffer, decoding) is ``step_together``'s, whichever, on
numpy: with the onnxruntime engine (``StreamingPlanner.from_checkpoint``) the planner runs without torch.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tokenizers import Tokenizer

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import HAPFIConfig
from hapfi_ros.model.engines import FRAME_PASSED, StepEngine, load_engine, onnxruntime_engine
from hapfi_ros.model.heads import HEADS, decode_avoiding, log_softmax
from hapfi_ros.model.inputs import box_mask, image_input
from hapfi_ros.model.tokenizer import encode_texts, instruction_text, pack_token_ids, trim_padding
from hapfi_ros.subgoal import SubGoal, as_words, history_parts, noted_refusals

if TYPE_CHECKING:
    from hapfi_ros.model.hapfi import HAPFI


@dataclass
class Prediction:
    """The predicted sub-goal (``heads.decode``: argmax of each head, or ``heads.decode_avoiding`` the refused
    sub-goals), the softmax probability of each of its classes, the logits; ``frame_withdrawn`` where the row's
    frame check read the frame as no frame (it did not show what its detections say)."""

    subgoal: SubGoal
    scores: dict[str, float]
    logits: dict[str, np.ndarray] = field(default_factory=dict, repr=False)  # (n_classes,) float32 per head
    frame_withdrawn: bool = False

    @classmethod
    def from_logits(cls, outputs: Mapping[str, np.ndarray], row: int = 0,
                    refused: Collection[SubGoal] = frozenset()) -> Prediction:
        """The prediction for batch row ``row`` of an engine's outputs (``StepEngine``), none of the ``refused``
        sub-goals."""
        row_logits = {name: np.array(outputs[name][row]) for name in HEADS}
        subgoal = decode_avoiding(row_logits, refused)
        scores = {name: float(np.exp(log_softmax(row_logits[name])[index]))
                  for name, index in zip(HEADS, subgoal.indices, strict=True)}
        return cls(subgoal, scores, row_logits, FRAME_PASSED in outputs and not bool(outputs[FRAME_PASSED][row]))


class HistoryBuffer:
    """The last l frame embeddings with their running sum, and the sub-goal history S_<n."""

    def __init__(self, history_length: int):
        if history_length < 1:
            raise InvalidInput(f"history_length must be at least 1, got {history_length}")
        self.history_length = history_length
        self._frames: deque[np.ndarray] = deque()
        self._sum: np.ndarray | None = None  # float64, as HAPFI.history_means sums
        self._subgoals: list[SubGoal] = []
        #: (sum, evicted frame) for withdraw_frame
        self._before_add: tuple[np.ndarray | None, np.ndarray | None] | None = None

    def clear(self) -> None:
        self._frames.clear()
        self._sum = None
        self._subgoals.clear()
        self._before_add = None

    def add_frame(self, embedding: np.ndarray) -> None:
        """Keep one frame's embedding (P, D); the oldest leaves once l are kept."""
        embedding = np.asarray(embedding, dtype=np.float64)
        previous = self._sum
        self._sum = embedding.copy() if previous is None else previous + embedding  # a new array: previous kept
        self._frames.append(embedding)
        evicted = self._frames.popleft() if len(self._frames) > self.history_length else None
        if evicted is not None:
            self._sum -= evicted
        self._before_add = (previous, evicted)

    def withdraw_frame(self) -> None:
        """Undo the last ``add_frame`` (exactly: the sum and the evicted frame come back); no-op if already undone."""
        if self._before_add is None:
            return
        self._sum, evicted = self._before_add
        self._frames.pop()
        if evicted is not None:
            self._frames.appendleft(evicted)
        self._before_add = None

    def frame_mean(self) -> tuple[np.ndarray | None, int]:
        """(mean of the kept embeddings (P, D) float64 or None when empty, how many are kept)."""
        if not self._frames:
            return None, 0
        return self._sum / len(self._frames), len(self._frames)

    def __len__(self) -> int:
        return len(self._frames)

    def add_subgoal(self, subgoal: SubGoal) -> None:
        self._subgoals.append(subgoal)

    @property
    def subgoals(self) -> tuple[SubGoal, ...]:
        return tuple(self._subgoals)


class HistoryTokens:
    """The token ids of sub-goal histories (``subgoal.history_string`` through ``encode_texts``), each sub-goal
    and each refusal tokenized once.

    BERT's normaliser and pre-tokenizer split a history at its spaces before WordPiece reads each word (and
    ``as_words`` changes words one by one), so a history's ids are the ids of its parts
    (``subgoal.history_parts``, which ``history_string`` joins) one after the other. A planner step then
    tokenizes only what it has not met before: a 60-sub-goal history cost 0.6 ms a step to tokenize afresh.
    The cache holds one entry per distinct sub-goal and refusal met, a few hundred in an episode's vocabulary.
    """

    def __init__(self, tokenizer: Tokenizer, words: bool):
        self.tokenizer, self.words = tokenizer, words
        self._ids: dict[SubGoal | tuple[SubGoal, str], list[int]] = {}

    def encode(self, histories: Sequence[tuple[Sequence[SubGoal], Sequence[tuple[SubGoal, str]]]],
               max_tokens: int) -> tuple[np.ndarray, np.ndarray]:
        """(sub-goals, refusals) of each history -> what ``encode_texts(tokenizer, [history_string(...)],
        max_tokens, keep="end")`` gives: ids and mask (B, max_tokens), the most recent tokens kept."""
        token_ids = []
        for subgoals, refusals in histories:
            ids: list[int] = []
            for key, text in history_parts(subgoals, refusals):
                ids += self._piece(key, text)
            token_ids.append(ids)
        return pack_token_ids(self.tokenizer, token_ids, max_tokens, keep="end")

    def _piece(self, key: SubGoal | tuple[SubGoal, str], text: str) -> list[int]:
        ids = self._ids.get(key)
        if ids is None:
            ids = self._ids[key] = self.tokenizer.encode(as_words(text) if self.words else text,
                                                         add_special_tokens=False).ids
        return ids


class StreamingPlanner:
    """One episode at a time: ``reset(instruction)``, then ``step(frame)`` / ``executed(subgoal, success)`` in turn.

    A refused sub-goal (``success`` False: a precondition failed, the world is unchanged) leaves no trace in the
    history, neither its sub-goal nor the frame it was planned from (the next step's frame shows that same state;
    as in training, every history entry is a sub-goal that was carried out, with the frame it started from). It
    joins ``refused``, which ``step`` avoids until a sub-goal succeeds.

    ``engine`` computes the step and encodes the instruction: a name of ``engines.ENGINES`` ("onnxruntime" runs
    ``checkpoint``'s exported graphs: ``hapfi export``), or an engine already loaded (``engines.load_engine``),
    which planners stepped together share and which carries the row's config. ``model`` may be None where the
    engine is loaded (``from_checkpoint`` with onnxruntime: no torch).
    """

    def __init__(self, model: HAPFI | None, tokenizer: Tokenizer, history_length: int | None = None,
                 device: str = "cpu", score_threshold: float = 0.0, engine: str | StepEngine = "torch",
                 checkpoint: str | Path | None = None):
        self.model = None if model is None else model.to(device).eval()
        self.tokenizer = tokenizer
        self.engine = load_engine(engine, self.model, checkpoint, device) if isinstance(engine, str) else engine
        self.config: HAPFIConfig = self.engine.config
        self.score_threshold = score_threshold
        self.history_tokens = HistoryTokens(tokenizer, self.config.subgoal_words)
        self.buffer = HistoryBuffer(history_length if history_length is not None else self.config.history_length)
        self._instruction: tuple[np.ndarray, np.ndarray] | None = None  # E^I (1, T, Dt), mask (1, T)
        self._steps = 0
        self.refused: set[SubGoal] = set()
        #: The refusals a ``refusal_input`` row reads (``subgoal.noted_refusals``: a Navigate keeps them).
        self.refusal_notes: tuple[tuple[SubGoal, str], ...] = ()

    @classmethod
    def from_checkpoint(cls, folder: str | Path, engine: str = "torch", device: str = "cpu", threads: int = 0,
                        history_length: int | None = None, score_threshold: float = 0.0) -> StreamingPlanner:
        """The planner of checkpoint ``folder`` on ``engine`` with ``threads`` CPU threads (0: one per core).
        onnxruntime reads the config, the tokenizer and the exported graphs only, and imports no torch; torch
        loads the weights (``checkpoint.load_checkpoint``)."""
        from hapfi_ros.model.checkpoint import load_checkpoint, read_checkpoint

        if engine == "onnxruntime":
            config, tokenizer, _ = read_checkpoint(folder)
            return cls(None, tokenizer, history_length, device, score_threshold,
                       onnxruntime_engine(config, folder, device, threads))
        try:
            import torch
        except ImportError:
            raise InvalidInput("the torch engine needs torch (pip install -r requirements.txt); without it, use "
                               "engine onnxruntime on an exported checkpoint") from None
        if threads:
            torch.set_num_threads(threads)
        model, tokenizer, _ = load_checkpoint(folder, device)
        return cls(model, tokenizer, history_length, device, score_threshold, engine, folder)

    @property
    def history_length(self) -> int:
        return self.buffer.history_length

    @property
    def steps(self) -> int:
        """Steps answered since the last reset."""
        return self._steps

    def reset(self, instruction: str, steps: Sequence[str] = ()) -> None:
        """New episode: history emptied, the instruction encoded once and cached. ``steps``: the step-by-step
        instructions, which a goal+steps model reads after the goal (``instruction_text``) and others ignore."""
        if not isinstance(instruction, str) or not instruction.strip():
            raise InvalidInput("the instruction is empty; publish the task's high-level instruction text")
        config = self.config
        text = instruction_text(instruction, steps, config.instructions)
        ids, mask = trim_padding(*encode_texts(self.tokenizer, [text], config.max_instruction_tokens))
        self._instruction = (self.engine.encode_instruction(ids, mask), mask)
        self.buffer.clear()
        self._steps = 0
        self.refused.clear()
        self.refusal_notes = ()

    def executed(self, subgoal: SubGoal, success: bool = True, reason: str = "") -> None:
        """The executor reports sub-goal n-1 done: it joins S_<n; refused (``success`` False), it is only
        remembered in ``refused``, with its ``reason`` (a word of ``refusals.REFUSALS``) in ``refusal_notes``,
        which a model with ``refusal_input`` reads after S_<n, and the frame it was planned from leaves the
        history (class docstring)."""
        self.refusal_notes = noted_refusals(self.refusal_notes, subgoal, None if success else reason)
        if success:
            self.buffer.add_subgoal(subgoal)
            self.refused.clear()
        else:
            self.refused.add(subgoal)
            self.buffer.withdraw_frame()

    def _frame_inputs(self, rgb: np.ndarray | None, detections: Sequence[Mapping] | None,
                      width: int | None, height: int | None) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The row's inputs for one frame: rgb (1, 3, S, S), boxes (1, S, S).

        Detections are in pixels of a width x height image, the camera image's size unless given.
        """
        config = self.config
        rgb_input = boxes = None
        if config.uses_rgb:
            if rgb is None:
                raise InvalidInput(f"row {config.row!r} needs the camera image at every step")
            rgb_input = image_input(rgb, config.image_size)[None]
        if config.uses_boxes:
            if detections is None:
                raise InvalidInput(f"row {config.row!r} needs the detections at every step")
            if width is None or height is None:  # every row with boxes also has the image
                height, width = rgb.shape[:2]
            boxes = box_mask(detections, width, height, config.image_size, self.score_threshold)[None]
        return rgb_input, boxes

    def step(self, rgb: np.ndarray | None = None, detections: Sequence[Mapping] | None = None,
             width: int | None = None, height: int | None = None) -> Prediction:
        """Predict sub-goal n from the current frame (O_n, B_n), the cached past and S_<n.

        Only the current frame is encoded (only what the row uses); afterwards its embedding joins
        the history buffer as part of O_<n+1.
        """
        return step_together([self], [PlannerInput(rgb, detections, width, height)])[0]


@dataclass
class PlannerInput:
    """What one episode's planner is given at a step for ``step_together``: the current image and detections,
    as ``StreamingPlanner.step`` takes them."""

    rgb: np.ndarray | None = None
    detections: Sequence[Mapping] | None = None
    width: int | None = None
    height: int | None = None


def _stack_padded(arrays: Sequence[np.ndarray]) -> np.ndarray:
    """(1, T_i, ...) arrays -> (B, max T_i, ...), zero (False) padded at the end of axis 1."""
    if len(arrays) == 1:
        return arrays[0]
    length = max(array.shape[1] for array in arrays)
    stacked = np.zeros((len(arrays), length, *arrays[0].shape[2:]), dtype=arrays[0].dtype)
    for row, array in enumerate(arrays):
        stacked[row, :array.shape[1]] = array[0]
    return stacked


def step_together(planners: Sequence[StreamingPlanner], frames: Sequence[PlannerInput]) -> list[Prediction]:
    """One step of several episodes in one batched forward: ``planners[i].step(frames[i])`` for every i.

    The planners must share one model and engine; each keeps its own instruction and history. Padding changes
    no output, so each prediction is what its planner alone would give (up to float rounding).
    """
    if not planners or len(planners) != len(frames):
        raise InvalidInput(f"step_together needs one frame per planner, got {len(planners)} planners and "
                           f"{len(frames)} frames")
    first = planners[0]
    model, config = first.model, first.config
    if any(planner.model is not model or planner.engine != first.engine for planner in planners):
        raise InvalidInput("planners stepped together must share one model and engine")
    if any(planner._instruction is None for planner in planners):
        raise InvalidInput("no instruction yet: call reset(instruction) before step()")
    rgb = boxes = subgoal_ids = subgoal_mask = history = history_count = None
    if config.uses_vision:
        inputs = [planner._frame_inputs(frame.rgb, frame.detections, frame.width, frame.height)
                  for planner, frame in zip(planners, frames, strict=True)]
        rgb = np.concatenate([rgb for rgb, _ in inputs]) if config.uses_rgb else None
        boxes = np.concatenate([boxes for _, boxes in inputs]) if config.uses_boxes else None
    if config.uses_subgoals:
        # Each sub-goal is at least one token, so the last max_subgoal_tokens - 2 of them hold every
        # token encode_texts keeps: a step costs the same however long the episode has run.
        histories = [(planner.buffer.subgoals[-(config.max_subgoal_tokens - 2):],
                      planner.refusal_notes if config.refusal_input else ()) for planner in planners]
        subgoal_ids, subgoal_mask = trim_padding(*first.history_tokens.encode(histories, config.max_subgoal_tokens))
    if config.uses_visual_history:
        means = [planner.buffer.frame_mean() for planner in planners]
        empty = np.zeros((config.num_patches, config.vision_width), dtype=np.float32)
        history = np.stack([empty if mean is None else mean.astype(np.float32) for mean, _ in means])
        history_count = np.array([count for _, count in means], dtype=np.int64)
    instruction = _stack_padded([planner._instruction[0] for planner in planners])
    instruction_mask = _stack_padded([planner._instruction[1] for planner in planners])
    outputs, current = first.engine({"rgb": rgb, "boxes": boxes, "instruction": instruction,
                                    "instruction_mask": instruction_mask, "subgoal_ids": subgoal_ids,
                                    "subgoal_mask": subgoal_mask, "history": history,
                                    "history_count": history_count})
    predictions = [Prediction.from_logits(outputs, row, planner.refused) for row, planner in enumerate(planners)]
    for row, planner in enumerate(planners):
        if config.uses_visual_history:
            planner.buffer.add_frame(current[row])
        planner._steps += 1
    return predictions
