"""Teacher-forced step samples, batched by episode.

A batch is a list of whole episodes: every frame of an episode is encoded once and each step's
history term is the windowed mean of the frames before it (``HAPFI.history_means``), as the
project's design (docs/design.md §4) asks; the instruction is encoded once per episode. The
sub-goal history of step n is the expert's sub-goals before n (teacher forcing: what the executor
reports it did), or for a sequence collected closed loop (``dagger``) the sub-goals the planner executed.
"""

from __future__ import annotations

import ctypes
import os
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hapfi_ros.alfred.goals import Goal
from hapfi_ros.alfred.trajectories import Episode, step_instructions_of
from hapfi_ros.cameras import MIXED_SCENE_STYLE, TRAINING_SCENE_STYLES
from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import HAPFIConfig
from hapfi_ros.model.inputs import box_mask, image_input
from hapfi_ros.model.tokenizer import encode_texts, instruction_text, trim_padding
from hapfi_ros.subgoal import SubGoal, history_string, noted_refusals
from hapfi_ros.vocab import OBJECT_INDEX, TASK_TYPES


@dataclass
class StepSequence:
    """One episode as the model sees it: instruction, expert sub-goals and (for visual rows) frames.

    ``history`` is what was executed at each step (step n has ``history[:n]``); None is teacher forcing
    (the expert's sub-goals). ``refusals``, for a sequence collected closed loop with its refused steps kept:
    per step, the executor's reason where the sub-goal executed there was refused (it then joins no S_<m and
    its frame no O_<m, as in ``StreamingPlanner``), None where it was carried out; None: all were.
    ``pddl_params`` (ALFRED's) are for the training-only task heads.
    ``step_instructions`` (ALFRED's ``high_descs``) join the instruction of a goal+steps row (``make_batch``).
    """

    episode_id: str
    task_type: str
    instruction: str
    subgoals: list[SubGoal]
    recovery: list[bool] = field(default_factory=list)
    images: list[np.ndarray] | None = None
    detections: list[dict] | None = None
    #: Cached inputs (``cache_frames``): E^O of a frozen RGB encoder (T, P, Dv) and the box masks (T, S, S).
    rgb_embedding: torch.Tensor | None = None
    box_masks: torch.Tensor | None = None
    history: list[SubGoal] | None = None
    pddl_params: dict[str, Any] = field(default_factory=dict)
    step_instructions: tuple[str, ...] = ()
    refusals: list[str | None] | None = None

    def __post_init__(self) -> None:
        if not self.recovery:
            self.recovery = [False] * len(self.subgoals)
        if self.history is not None and len(self.history) != len(self.subgoals):
            raise ValueError(f"episode {self.episode_id}: {len(self.history)} executed sub-goals for "
                             f"{len(self.subgoals)} steps")
        if self.refusals is not None and (self.history is None or len(self.refusals) != len(self.subgoals)):
            raise ValueError(f"episode {self.episode_id}: refusals need the executed history, one per step")

    @property
    def carried(self) -> list[bool]:
        """Per step, whether the sub-goal executed there was carried out (not refused)."""
        return [True] * len(self.subgoals) if self.refusals is None else [reason is None for reason in self.refusals]

    @property
    def executed(self) -> list[SubGoal]:
        """The sub-goals of the history: ``history``, else the expert's."""
        return self.subgoals if self.history is None else self.history


def from_episode(episode: Episode) -> StepSequence:
    """A json_2.1.0 episode (no frames) as a step sequence."""
    return StepSequence(episode.episode_id, episode.task_type, episode.instruction, episode.subgoals,
                        pddl_params=episode.pddl_params, step_instructions=episode.step_instructions)


def from_synthetic(episode) -> StepSequence:
    """A rendered or bag-read ``SyntheticEpisode`` as a step sequence with its frames (its step-by-step
    instructions from its ``alfred/episode`` metadata, where that has them)."""
    return StepSequence(
        episode.metadata["episode"], episode.metadata.get("task_type", ""), episode.instruction,
        [step.expert for step in episode.steps], [step.recovery for step in episode.steps],
        [step.image for step in episode.steps], [step.detections for step in episode.steps],
        pddl_params=episode.metadata.get("pddl_params", {}),
        step_instructions=step_instructions_of(episode.metadata.get("step_instructions", []),
                                               f"episode {episode.metadata['episode']}: step_instructions"))


#: Random stream of the randomised half of the ``mixed`` scene style (beside ``FRAME_DROPOUT_STREAM`` = 2).
MIXED_STYLE_STREAM = 3


def episode_scene_styles(scene_style: str, count: int, seed: int) -> list[str]:
    """The scene style each of ``count`` episodes is rendered in: ``scene_style`` for all, or for ``mixed``
    (``cameras.TRAINING_SCENE_STYLES``) ``count // 2`` of them drawn with ``seed`` randomised, the rest plain."""
    if scene_style not in TRAINING_SCENE_STYLES:
        raise InvalidInput(f"unknown scene style {scene_style!r}; expected one of {', '.join(TRAINING_SCENE_STYLES)}")
    if scene_style != MIXED_SCENE_STYLE:
        return [scene_style] * count
    randomised = set(np.random.default_rng([seed, MIXED_STYLE_STREAM]).permutation(count)[:count // 2].tolist())
    return ["randomised" if index in randomised else "plain" for index in range(count)]


def history_strings(subgoals: Sequence[SubGoal], words: bool = False, refusals: Sequence[str | None] | None = None,
                    read_refusals: bool = False) -> list[str]:
    """S_<n for every step n of one episode (``words``: class names as words). ``refusals`` (``StepSequence``'s):
    a refused sub-goal joins no history; ``read_refusals`` (``config.refusal_input``): the refusals
    ``noted_refusals`` keeps follow the history with their reasons, as ``StreamingPlanner`` gives them."""
    if refusals is None:
        return [history_string(subgoals[:n], words) for n in range(len(subgoals))]
    texts, done, notes = [], [], ()
    for subgoal, reason in zip(subgoals, refusals, strict=True):
        texts.append(history_string(done, words, notes if read_refusals else ()))
        if reason is None:
            done.append(subgoal)
        notes = noted_refusals(notes, subgoal, reason)
    return texts


def task_targets(task_type: str, pddl_params: Mapping[str, Any]) -> list[int]:
    """The task heads' targets: class indices of ``heads.TASK_FIELDS`` from ALFRED's task type and
    ``pddl_params`` (as ``goals.Goal`` reads them; ``empty`` where a task has no such argument)."""
    goal = Goal.from_pddl_params(task_type, dict(pddl_params))
    task = goal.task
    names = (task.object_target, task.parent_target, task.mrecep_target, goal.toggle_target)
    unknown = [name for name in names if name not in OBJECT_INDEX]
    if unknown:
        raise InvalidInput(f"pddl_params name(s) {', '.join(unknown)} are no object class")
    return [TASK_TYPES.index(task_type), *(OBJECT_INDEX[name] for name in names), int(task.sliced)]


@dataclass
class Batch:
    """Tensors for a list of episodes; steps of all episodes are stacked in order."""

    instruction_ids: torch.Tensor      # (E, Ti) one row per episode
    instruction_mask: torch.Tensor     # (E, Ti)
    episode_of_step: torch.Tensor      # (N,) index of each step's episode
    steps_per_episode: list[int]
    subgoal_ids: torch.Tensor | None   # (N, Ts)
    subgoal_mask: torch.Tensor | None
    rgb: torch.Tensor | None           # (N, 3, S, S)
    boxes: torch.Tensor | None         # (N, S, S)
    targets: torch.Tensor              # (N, 3) action, object, receptacle
    recovery: torch.Tensor             # (N,) bool
    rgb_embedding: torch.Tensor | None = None  # (N, P, Dv) cached E^O in place of rgb
    task_targets: torch.Tensor | None = None   # (E, 6) heads.TASK_FIELDS, where the config has task heads
    carried: torch.Tensor | None = None        # (N,) bool, False where a kept refused step's frame leaves O_<m

    @property
    def steps(self) -> int:
        return int(self.targets.shape[0])

    def to(self, device: torch.device | str) -> Batch:
        moved = {name: value.to(device) if isinstance(value, torch.Tensor) else value
                 for name, value in self.__dict__.items()}
        return Batch(**moved)


def make_batch(sequences: Sequence[StepSequence], config: HAPFIConfig, tokenizer) -> Batch:
    """Tokenize and (where the row uses them) convert frames and boxes for a list of episodes."""
    instruction_ids, instruction_mask = map(torch.from_numpy, trim_padding(*encode_texts(
        tokenizer, [instruction_text(sequence.instruction, sequence.step_instructions, config.instructions)
                    for sequence in sequences], config.max_instruction_tokens)))
    lengths = [len(sequence.subgoals) for sequence in sequences]
    episode_of_step = torch.repeat_interleave(torch.arange(len(sequences)), torch.tensor(lengths))
    subgoal_ids = subgoal_mask = rgb = boxes = None
    if config.uses_subgoals:
        texts = [text for sequence in sequences for text in history_strings(
            sequence.executed, config.subgoal_words, sequence.refusals, config.refusal_input)]
        subgoal_ids, subgoal_mask = map(torch.from_numpy, trim_padding(*encode_texts(
            tokenizer, texts, config.max_subgoal_tokens, keep="end")))
    rgb_embedding = None
    if config.uses_vision:
        if config.uses_rgb and all(sequence.rgb_embedding is not None for sequence in sequences):
            rgb_embedding = torch.cat([sequence.rgb_embedding for sequence in sequences])
        if config.uses_boxes and all(sequence.box_masks is not None for sequence in sequences):
            boxes = torch.cat([sequence.box_masks for sequence in sequences]).long()
        if (config.uses_rgb and rgb_embedding is None) or (config.uses_boxes and boxes is None):
            missing = [sequence.episode_id for sequence in sequences if sequence.images is None]
            if missing:
                raise ValueError(f"row {config.row!r} needs frames, episode {missing[0]} has none "
                                 "(train visual rows on synthetic episodes or bags)")
            if config.uses_rgb and rgb_embedding is None:
                rgb = image_batch([image for sequence in sequences for image in sequence.images], config.image_size)
            if config.uses_boxes and boxes is None:
                boxes = torch.cat([frame_box_masks(sequence, config.image_size) for sequence in sequences])
    targets = torch.tensor([subgoal.indices for sequence in sequences for subgoal in sequence.subgoals])
    recovery = torch.tensor([flag for sequence in sequences for flag in sequence.recovery], dtype=torch.bool)
    task = (torch.tensor([task_targets(sequence.task_type, sequence.pddl_params) for sequence in sequences])
            if config.aux_task_weight > 0 else None)
    carried = (torch.tensor([flag for sequence in sequences for flag in sequence.carried])
               if any(sequence.refusals is not None for sequence in sequences) else None)
    return Batch(instruction_ids, instruction_mask, episode_of_step, lengths, subgoal_ids, subgoal_mask,
                 rgb, boxes, targets, recovery, rgb_embedding, task, carried)


def image_batch(images: Sequence[np.ndarray], size: int) -> torch.Tensor:
    """O_k of every (H, W, 3) uint8 image: (T, 3, size, size) float32 (``inputs.image_input``, stacked)."""
    return torch.from_numpy(np.stack([image_input(image, size) for image in images]))


def frame_box_masks(sequence: StepSequence, size: int) -> torch.Tensor:
    """B_k of every frame of a sequence: (T, size, size) int64."""
    return torch.from_numpy(np.stack([
        box_mask(d.get("detections", []), d.get("width", image.shape[1]), d.get("height", image.shape[0]), size)
        for d, image in zip(sequence.detections, sequence.images, strict=True)]))


class FrameStore:
    """Where ``cache_frames`` keeps the cached inputs of a run: memory-mapped files in a folder on disk, so that
    the kernel pages them in and out and a run's cache may exceed its memory (an epoch over all of ALFRED train
    caches about 17 GB). Each kind of tensor (E^O, box masks) fills segments of ``segment_steps`` frames; a
    segment file is unlinked as soon as it is mapped, so nothing is left on disk when the process ends, however
    it ends. ``keep`` returns views of the stored copy, read as the tensors they replace."""

    def __init__(self, folder: str | os.PathLike, segment_steps: int = 16_384):
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            tempfile.TemporaryFile(dir=self.folder).close()
        except OSError as error:
            raise InvalidInput(f"cannot keep the frame cache in {self.folder}: {error.strerror or error}; "
                               "give a folder on a disk this process can write to") from error
        self.segment_steps = segment_steps
        #: Per kind (dtype and frame shape): the segment being filled and the frames it holds.
        self.filling: dict[tuple, tuple[np.memmap, int]] = {}
        self.segments = 0

    def keep(self, frames: torch.Tensor) -> torch.Tensor:
        """A view of ``frames`` (T, ...) stored in this store's files."""
        array = frames.numpy()
        kind = (array.dtype.str, array.shape[1:])
        segment, used = self.filling.get(kind, (None, 0))
        if segment is None or used + len(array) > len(segment):
            segment, used = self._new_segment(array.dtype, array.shape[1:], max(self.segment_steps, len(array))), 0
        segment[used:used + len(array)] = array
        self.filling[kind] = (segment, used + len(array))
        return torch.from_numpy(segment[used:used + len(array)])

    def _new_segment(self, dtype: np.dtype, frame_shape: tuple[int, ...], steps: int) -> np.memmap:
        handle, name = tempfile.mkstemp(prefix="frames-", suffix=".bin", dir=self.folder)
        try:
            segment = np.memmap(name, dtype=dtype, mode="w+", shape=(steps, *frame_shape))
        finally:
            os.close(handle)
            os.unlink(name)
        self.segments += 1
        return segment


def release_free_memory() -> None:
    """Hand the C heap's free pages back to the system (glibc's ``malloc_trim``; nothing elsewhere). Rendering
    and encoding thousands of episodes leaves the heap fragmented: on the 2-core VM, caching 256 episodes kept
    about 690 KB per episode of freed but resident memory, about 14 GB over all of ALFRED train, against 30 MB
    in all after a trim."""
    process = ctypes.CDLL(None)  # the symbols the process has loaded, the C library's among them
    if hasattr(process, "malloc_trim"):
        process.malloc_trim(0)


@torch.no_grad()
def cache_frames(sequence: StepSequence, model, chunk: int = 128, store: FrameStore | None = None) -> StepSequence:
    """The sequence with its model inputs computed once: E^O of the model's frozen RGB encoder (float16)
    and the box masks (uint8), its images and detections dropped (what training over epochs keeps); in
    ``store``'s files where one is given, else in memory."""
    config = model.config
    keep = store.keep if store is not None else (lambda frames: frames)
    if config.uses_rgb:
        if not config.freeze_rgb:
            raise ValueError("only a frozen RGB encoder's output can be cached (freeze_rgb)")
        device = next(model.rgb.parameters()).device
        images = sequence.images
        sequence.rgb_embedding = keep(torch.cat([model.rgb(image_batch(images[start:start + chunk],
                                                                       config.image_size).to(device)).cpu()
                                                 for start in range(0, len(images), chunk)]).half())
    if config.uses_boxes:
        sequence.box_masks = keep(frame_box_masks(sequence, config.image_size).to(torch.uint8))
    sequence.images = sequence.detections = None
    return sequence


def episode_batches(count: int, steps: Sequence[int], steps_per_batch: int, rng: np.random.Generator | None,
                    ) -> Iterator[list[int]]:
    """Group episode indices into batches of about ``steps_per_batch`` steps (shuffled when ``rng`` is given)."""
    order = rng.permutation(count) if rng is not None else np.arange(count)
    batch: list[int] = []
    total = 0
    for index in order:
        batch.append(int(index))
        total += steps[index]
        if total >= steps_per_batch:
            yield batch
            batch, total = [], 0
    if batch:
        yield batch


#: How ``FrameDropout`` replaces a sequence's RGB frames, in equal shares of the dropped sequences.
FRAME_DROPOUT_MODES = ("blank", "swap", "noise")
#: Random stream of ``FrameDropout`` (beside the trainer's ``CLOSED_LOOP_STREAM`` = 1).
FRAME_DROPOUT_STREAM = 2
#: Noise frames drawn once per run; each noised step shows one of them (so that a frozen encoder's E^O of
#: them is computed once, as the cached frames' is).
NOISE_FRAMES = 64


def donor_steps(steps: int, donor_steps: int) -> list[int]:
    """Which of a donor's ``donor_steps`` frames each of ``steps`` steps shows: its own index, the donor's last
    frame past the donor's end."""
    return [min(step, donor_steps - 1) for step in range(steps)]


@dataclass
class FrameDropout:
    """Modality dropout: in ``share`` of the training sequences of each epoch every RGB frame says nothing, so
    that the fusion learns to fall back on the boxes and the history where a frame is unlike its training
    frames. A dropped sequence's frames are, in equal shares (``FRAME_DROPOUT_MODES``): ``blank`` (black),
    ``swap`` (another training sequence's, cut to this one's length or its last frame repeated) or ``noise``
    (uniform noise, one of ``NOISE_FRAMES`` drawn per step). Labels, sub-goal history, detections and box
    masks are the sequence's own. It acts where the frames are: on the images before ``make_batch`` encodes
    them, or, where a frozen encoder's E^O is cached (``cache_frames``), on that cache, with the same
    encoder's E^O of the same blank and noise frames (``encode_with``). Which sequences, their modes, donors
    and noise are drawn from (seed, epoch, sequence index): the same in every process and every run."""

    share: float
    seed: int
    image_size: int
    blank: np.ndarray = field(init=False, repr=False)
    noise: np.ndarray = field(init=False, repr=False)
    #: The frozen encoder's E^O (float16) of ``blank`` (1, P, Dv) and of ``noise`` (NOISE_FRAMES, P, Dv).
    blank_embedding: torch.Tensor | None = field(default=None, init=False, repr=False)
    noise_embedding: torch.Tensor | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.share <= 1.0:
            raise InvalidInput(f"the frame dropout share must lie between 0 and 1, got {self.share}")
        rng = np.random.default_rng([self.seed, FRAME_DROPOUT_STREAM])
        size = self.image_size
        self.blank = np.zeros((size, size, 3), np.uint8)
        self.noise = rng.integers(0, 256, (NOISE_FRAMES, size, size, 3), dtype=np.uint8)

    @torch.no_grad()
    def encode_with(self, model) -> None:
        """Compute the frozen RGB encoder's E^O of the blank and noise frames, for sequences whose E^O is cached."""
        device = next(model.rgb.parameters()).device
        frames = image_batch([self.blank, *self.noise], self.image_size)
        embedding = model.rgb(frames.to(device)).cpu().half()
        self.blank_embedding, self.noise_embedding = embedding[:1], embedding[1:]

    def modes(self, count: int, epoch: int) -> dict[int, str]:
        """The dropped sequences of ``epoch`` among ``count`` and their modes: round(share * count) of them drawn
        with (seed, epoch), the modes in turn (equal shares, within one)."""
        rng = np.random.default_rng([self.seed, FRAME_DROPOUT_STREAM, epoch])
        chosen = rng.permutation(count)[:round(self.share * count)]
        return {int(index): FRAME_DROPOUT_MODES[turn % len(FRAME_DROPOUT_MODES)] for turn, index in enumerate(chosen)}

    def drop(self, sequence: StepSequence, mode: str, index: int, count: int, epoch: int,
             fetch: Callable[[int], StepSequence]) -> StepSequence:
        """``sequence`` (index ``index`` of ``count``) with its frames replaced as ``mode`` says; ``fetch(i)`` gives
        sequence i as the source holds it (the donor of ``swap``). The sequence given is not changed."""
        rng = np.random.default_rng([self.seed, FRAME_DROPOUT_STREAM, epoch, index])
        steps = len(sequence.subgoals)
        donor = fetch((index + 1 + int(rng.integers(count - 1))) % count) if mode == "swap" and count > 1 else sequence
        picks = rng.integers(NOISE_FRAMES, size=steps) if mode == "noise" else donor_steps(steps, len(donor.subgoals))
        if sequence.rgb_embedding is not None:
            if self.blank_embedding is None:
                raise ValueError("cached E^O needs the blank and noise frames encoded first (encode_with)")
            embedding = {"blank": lambda: self.blank_embedding.expand(steps, -1, -1),
                         "noise": lambda: self.noise_embedding[picks],
                         "swap": lambda: donor.rgb_embedding[picks]}[mode]()
            return replace(sequence, rgb_embedding=embedding)
        images = {"blank": lambda: [self.blank] * steps, "noise": lambda: list(self.noise[picks]),
                  "swap": lambda: [donor.images[pick] for pick in picks]}[mode]()
        return replace(sequence, images=images)
