"""Training HAPFI on ALFRED: teacher-forced steps, validation on a train hold-out, best checkpoint kept.

Single process or ``torchrun`` (DDP; gloo on CPU, nccl on GPUs). Every rank builds the same shuffled
list of global batches from the seed and takes its share of each; the loss is normalised by the
global number of steps, so N processes compute the same update as one process with the same global
batch.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from hapfi_ros.alfred.trajectories import Episode, load_episodes
from hapfi_ros.cameras import (
    DEFAULT_CAMERA,
    DEFAULT_SCENE_STYLE,
    IDENTITY_CAMERA,
    CameraSpec,
    refuse_heldout,
    resolve_camera,
)
from hapfi_ros.errors import InvalidInput
from hapfi_ros.evaluation.metrics import Scorer
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.model.checkpoint import load_checkpoint, save_checkpoint
from hapfi_ros.model.config import ROWS, STEPS_INSTRUCTION_TOKENS, HAPFIConfig, preset_config
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.heads import subgoal_loss, task_loss
from hapfi_ros.model.tokenizer import instruction_text, train_tokenizer
from hapfi_ros.training.dataset import (
    Batch,
    FrameDropout,
    FrameStore,
    StepSequence,
    cache_frames,
    episode_batches,
    episode_scene_styles,
    from_episode,
    make_batch,
    release_free_memory,
)
from hapfi_ros.training.holdout import HOLDOUT_FRACTION, in_holdout
from hapfi_ros.training.prediction import StepModel, predict_sequences
from hapfi_ros.vocab import OBJECTS

#: Render seed of the train hold-out: every run, and the checkpoint it would replace, sees the same frames.
HOLDOUT_SEED = 12345
#: A run that does not replace the checkpoint in its folder logs here (train_log.jsonl stays the checkpoint's).
NOT_KEPT_LOG, NOT_KEPT_PLOT = "train_log.not_kept.jsonl", "training.not_kept.png"
#: Second seed of the random stream that draws the closed-loop episodes (the first is the run's seed).
CLOSED_LOOP_STREAM = 1
#: The camera that the selection of rows reading RGB also scores the hold-out through (``--selection-camera``).
SELECTION_CAMERA = "randomised"
#: ``--selection-camera`` value that scores the plain hold-out only.
NO_SELECTION_CAMERA = "none"
#: What the selection keeps of the hold-out scored through the selection camera (``score_holdout``).
CAMERA_SUMMARY_KEYS = ("total", "actions", "objects", "receptacles", "recovery_steps", "recovery_total", "selection")


def state_folder(out: Path) -> Path:
    """Where an unfinished run keeps what ``--resume`` needs (beside the checkpoint, removed when done)."""
    return out.with_name(out.name + ".resume")


def epoch_folder(out: Path, epoch: int) -> Path:
    """Where ``--save-epochs`` keeps the checkpoint of each epoch (beside the kept one, never in it)."""
    return out.with_name(out.name + ".epochs") / f"epoch-{epoch}"


@dataclass
class TrainOptions:
    """Everything ``hapfi train`` takes."""

    alfred_dir: str
    out: str
    row: str = "lang"
    preset: str = "small"
    navigate_target: str = "location"
    instructions: str = "goal"      # config.INSTRUCTIONS: the goal alone or the goal and the step-by-step ones
    epochs: int = 3
    batch_steps: int = 256          # steps per global batch (whole episodes are kept together)
    lr: float = 5e-4
    weight_decay: float = 0.01
    seed: int = 0
    resume: bool = False
    holdout_fraction: float = HOLDOUT_FRACTION
    limit: int = 0                  # use N training episodes drawn at random with the seed (0 = all)
    synthetic: bool = False         # language row on rendered episodes (with failures), as the visual rows
    failure_rate: float = 0.3       # synthetic episodes of the visual rows
    holdout_failure_rate: float = 0.5  # the rendered hold-out's share of episodes with failures (selection)
    recovery_weight: float = 1.0    # loss weight of recovery steps (the rest weigh 1)
    vision_lr: float = 0.0          # learning rate of what --init-from did not start (0 = lr)
    bf16: bool = False              # forward in bfloat16 autocast (AMX on CPU, tensor cores on GPU); fp32 weights
    device: str = "cpu"
    overrides: str = ""             # JSON object of config overrides, e.g. '{"dropout": 0.0}'
    init_from: str = ""             # checkpoint whose tokenizer and language side start this model
    closed_loop_from: str = ""      # DAgger: checkpoint rolled out closed loop on train episodes (``dagger``)
    closed_loop_episodes: int = 0   # train episodes it runs, drawn with the seed (0 = no closed-loop states)
    closed_loop_failure_rate: float = 0.5  # share of those episodes with injected failures
    save_epochs: bool = False       # also keep every epoch's checkpoint (``epoch_folder``), kept or not
    frame_dropout: float = 0.0      # share of training sequences per epoch whose RGB frames say nothing (FrameDropout)
    selection_camera: str = SELECTION_CAMERA  # rows reading RGB: the hold-out also scored through it ("none": not)
    scene_style: str = DEFAULT_SCENE_STYLE  # how training renders: plain, randomised or mixed (episode_scene_styles)
    camera: str = DEFAULT_CAMERA    # the camera of the training, hold-out and closed-loop renders (never held-out)
    frame_cache_dir: str = ""       # cached frame inputs in memory-mapped files there (FrameStore); "": in memory
    progress: bool = True


def is_main() -> bool:
    return not dist.is_initialized() or dist.get_rank() == 0


def split_episodes(episodes: Sequence[Episode], fraction: float) -> tuple[list[Episode], list[Episode]]:
    """(training, hold-out) by trajectory, so no trajectory is on both sides."""
    train = [episode for episode in episodes if not in_holdout(episode.episode_id, fraction)]
    holdout = [episode for episode in episodes if in_holdout(episode.episode_id, fraction)]
    return train, holdout


def run_episodes(alfred_dir: str, navigate_target: str, limit: int, seed: int,
                 holdout_fraction: float) -> tuple[list[Episode], list[Episode]]:
    """(training, hold-out) episodes of a run: ALFRED train, ``limit`` of them drawn with the seed (0 = all)."""
    episodes = load_episodes(alfred_dir, "train", navigate_target)
    if limit and limit < len(episodes):
        chosen = np.random.default_rng(seed).choice(len(episodes), limit, replace=False)
        episodes = [episodes[index] for index in sorted(chosen)]
    return split_episodes(episodes, holdout_fraction)


class SequenceSource:
    """Step sequences for the episodes of a split: plain for the language row, rendered for visual rows.

    With a ``cache_model`` (a visual row whose RGB encoder is frozen) every episode is rendered once
    (seed ``cache_seed``) and kept with its inputs computed (``cache_frames``): epochs then re-use the
    same renders, and an update costs no rendering and no RGB encoding. Fixed sequences of no episode
    (closed-loop states, ``add``) follow the episodes' indices.
    """

    def __init__(self, episodes: Sequence[Episode], rendered: bool, image_size: int, failure_rate: float,
                 cache_model: HAPFI | None = None, cache_seed: int = 0, progress: bool = False,
                 camera: CameraSpec | None = None, scene_style: str = DEFAULT_SCENE_STYLE,
                 store: FrameStore | None = None):
        """``camera``: the frames are rendered through it (never one of the held-out family); ``scene_style``:
        in that style, or ``mixed``, a half of the episodes drawn with ``cache_seed`` randomised; ``store``: where
        the cached inputs are kept (None: in memory)."""
        self.episodes = list(episodes)
        self.rendered = rendered
        self.image_size = image_size
        self.failure_rate = failure_rate
        self.camera = None if camera is None else refuse_heldout(camera, "training and selection")
        self.scene_styles = episode_scene_styles(scene_style, len(self.episodes), cache_seed)
        self.cached: list[StepSequence] | None = None
        self.added: list[StepSequence] = []
        if cache_model is not None:
            self.cached = []
            indices = range(len(self.episodes))
            for start in tqdm(range(0, len(self.episodes), 64), desc="render and encode", unit="batch",
                              disable=not progress):
                self.cached += [cache_frames(sequence, cache_model, store=store)
                                for sequence in self._render(indices[start:start + 64], cache_seed)]
                release_free_memory()
        self.steps = ([len(sequence.subgoals) for sequence in self.cached] if self.cached is not None
                      else [self._step_count(episode) for episode in self.episodes])

    def _step_count(self, episode: Episode) -> int:
        return len(episode.steps) + (2 if self.rendered else 0)  # rough: failures add a step or two

    def _render(self, indices: Sequence[int], seed: int) -> list[StepSequence]:
        from hapfi_ros.alfred.synth import Appearance, render_episode
        from hapfi_ros.training.dataset import from_synthetic
        camera = self.camera or IDENTITY_CAMERA
        return [from_synthetic(render_episode(self.episodes[index], seed=seed * 1_000_003 + index,
                                              size=self.image_size, failure_rate=self.failure_rate,
                                              appearance=Appearance(camera, self.scene_styles[index])))
                for index in indices]

    def __len__(self) -> int:
        return len(self.steps)

    def add(self, sequences: Sequence[StepSequence]) -> None:
        """Append fixed sequences: indices len(episodes) on."""
        self.added += sequences
        self.steps += [len(sequence.subgoals) for sequence in sequences]

    def sequences(self, indices: Sequence[int], seed: int) -> list[StepSequence]:
        """The sequences of these indices: the episodes' first, then the added ones."""
        count = len(self.episodes)
        added = [self.added[index - count] for index in indices if index >= count]
        return self._episode_sequences([index for index in indices if index < count], seed) + added

    def _episode_sequences(self, indices: Sequence[int], seed: int) -> list[StepSequence]:
        if self.cached is not None:
            return [self.cached[index] for index in indices]
        if not self.rendered:
            return [from_episode(self.episodes[index]) for index in indices]
        return self._render(indices, seed)


class BatchDataset(torch.utils.data.Dataset):
    """Item i is this rank's share of global batch i, ready as tensors (built in a loader worker); with a
    ``dropout``, the sequences it drops in ``epoch`` have their frames replaced first."""

    def __init__(self, source: SequenceSource, batches: list[list[int]], seed: int, config, tokenizer,
                 rank: int, world: int, dropout: FrameDropout | None = None, epoch: int = 0):
        self.source, self.batches, self.seed = source, batches, seed
        self.config, self.tokenizer, self.rank, self.world = config, tokenizer, rank, world
        self.dropout, self.epoch = dropout, epoch
        self.dropped = dropout.modes(len(source), epoch) if dropout is not None else {}

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, index: int) -> tuple[Batch, int]:
        indices = self.batches[index]
        sequences = self.source.sequences(indices, self.seed)
        if self.dropped:
            sequences = [self.dropout.drop(sequence, self.dropped[at], at, len(self.source), self.epoch,
                                           lambda donor: self.source.sequences([donor], self.seed)[0])
                         if at in self.dropped else sequence for at, sequence in zip(indices, sequences, strict=True)]
        total = sum(len(sequence.subgoals) for sequence in sequences)
        local = sequences[self.rank::self.world]
        return make_batch(local, self.config, self.tokenizer), total


def selection_score(holdout: dict) -> float:
    """The criterion on one hold-out: its Total plus half its recovery-step Total where the hold-out has
    recovery steps (so a row that never recovers cannot win on a tenth of a point of Total), else Total.
    Rows reading RGB combine it over plain frames and the selection camera (``combined_selection``)."""
    if holdout.get("recovery_steps"):
        return holdout["total"] + 0.5 * holdout["recovery_total"]
    return holdout["total"]


def combined_selection(plain: float, seen: float) -> float:
    """The one criterion that picks a checkpoint of a row reading RGB: the mean of ``selection_score`` on the
    plain hold-out and on the same hold-out through the selection camera, so that an epoch gains as much by
    a point under that camera as by a point on the renderer's own frames."""
    return 0.5 * (plain + seen)


def selection_camera(name: str, uses_rgb: bool) -> CameraSpec | None:
    """The camera ``--selection-camera`` names for a row (None: plain only, for rows that read no pixels or
    with ``none``); a camera of the held-out family is refused."""
    if not uses_rgb or name == NO_SELECTION_CAMERA:
        return None
    return refuse_heldout(resolve_camera(name), "--selection-camera")


def check_closed_loop(options: TrainOptions) -> None:
    """The DAgger options make sense together: a teacher checkpoint that exists and is not ``--out`` itself (a
    resumed run would roll out what the interrupted one wrote), and a number of episodes."""
    if bool(options.closed_loop_from) != bool(options.closed_loop_episodes):
        raise InvalidInput("DAgger needs both --closed-loop-from CHECKPOINT and --closed-loop-episodes N")
    if not options.closed_loop_from:
        return
    teacher = Path(options.closed_loop_from)
    if not (teacher / "model.safetensors").is_file():
        raise InvalidInput(f"--closed-loop-from {teacher} is not a checkpoint folder (no model.safetensors)")
    if teacher.resolve() == Path(options.out).resolve():
        raise InvalidInput("--closed-loop-from must not be --out: copy the checkpoint to roll out elsewhere first")


def closed_loop_sequences(options: TrainOptions, episodes: Sequence[Episode], image_size: int,
                          cache_model: HAPFI | None, device: str, progress: bool,
                          keep_refused: bool = False, store: FrameStore | None = None) -> list[StepSequence]:
    """DAgger (``dagger``): the states ``closed_loop_from`` reaches on ``closed_loop_episodes`` of the train
    episodes drawn with the seed, frames rendered at ``image_size`` (the trained model's, as its other
    episodes), labelled by the oracle, their frames cached (in ``store`` where given) when ``cache_model`` is given;
    ``keep_refused`` for a model that reads refusals (``dagger.Trace``)."""
    from hapfi_ros.alfred.synth import Appearance
    from hapfi_ros.closed_loop import CheckpointRollout
    from hapfi_ros.training.dagger import collect

    planner = CheckpointRollout(options.closed_loop_from, device)
    if planner.config.navigate_target != options.navigate_target:
        raise InvalidInput(f"{options.closed_loop_from} plans under the {planner.config.navigate_target!r} Navigate "
                           f"convention, this run trains {options.navigate_target!r}")
    count = min(options.closed_loop_episodes, len(episodes))
    chosen = np.random.default_rng([options.seed, CLOSED_LOOP_STREAM]).choice(len(episodes), count, replace=False)
    camera = resolve_camera(options.camera)
    appearances = [Appearance(camera, style) for style in episode_scene_styles(options.scene_style, count,
                                                                               options.seed)]
    collection = collect(planner, [episodes[index] for index in sorted(chosen)], options.seed,
                         options.closed_loop_failure_rate, size=image_size, progress=progress,
                         appearances=appearances, keep_refused=keep_refused)
    if is_main():
        print(f"closed loop: {collection.states} states of {options.closed_loop_from} on {count} train episodes "
              f"({collection.cut} cut by the oracle) in {collection.seconds:.0f} s")
    if cache_model is None:
        return collection.sequences
    cached = [cache_frames(sequence, cache_model, store=store) for sequence in collection.sequences]
    release_free_memory()
    return cached


def holdout_sources(episodes: Sequence[Episode], rendered: bool, image_size: int, failure_rate: float,
                    camera: CameraSpec | None, cache_model: HAPFI | None = None, progress: bool = False,
                    scene_style: str = DEFAULT_SCENE_STYLE, training_camera: CameraSpec | None = None,
                    store: FrameStore | None = None) -> tuple[SequenceSource, SequenceSource | None]:
    """The hold-out as selection scores it (render seed ``HOLDOUT_SEED``), in the run's ``scene_style``: through
    the run's ``training_camera`` (None: the frames as drawn), and through ``camera`` where there is one (the
    same worlds, failures and detections; only the frames differ); cached inputs in ``store`` where given."""
    plain = SequenceSource(episodes, rendered, image_size, failure_rate, cache_model, HOLDOUT_SEED, progress,
                           training_camera, scene_style, store)
    seen = (None if camera is None else SequenceSource(episodes, rendered, image_size, failure_rate, cache_model,
                                                       HOLDOUT_SEED, progress, camera, scene_style, store))
    return plain, seen


def score_holdout(model: HAPFI, tokenizer, plain: SequenceSource, seen: SequenceSource | None, device: str) -> dict:
    """The hold-out summary that selects a checkpoint: ``validate`` on ``plain``; with ``seen`` (the hold-out
    through the selection camera) its main figures under ``camera``, the plain criterion as
    ``plain_selection`` and ``selection`` the ``combined_selection`` of both."""
    summary = validate(model, tokenizer, plain, HOLDOUT_SEED, device)
    if seen is not None:
        camera = validate(model, tokenizer, seen, HOLDOUT_SEED, device)
        summary["camera"] = {"name": seen.camera.name, **{key: camera[key] for key in CAMERA_SUMMARY_KEYS
                                                          if key in camera}}
        summary["plain_selection"] = summary["selection"]
        summary["selection"] = combined_selection(summary["selection"], camera["selection"])
    return summary


def validate(model: HAPFI, tokenizer, source: SequenceSource, seed: int, device: str) -> dict:
    scorer = Scorer()
    indices = list(range(len(source.episodes)))
    for start in range(0, len(indices), 32):
        sequences = source.sequences(indices[start:start + 32], seed)
        for sequence, predicted in zip(sequences, predict_sequences(model, tokenizer, sequences, device), strict=True):
            scorer.add_episode(sequence.episode_id, sequence.task_type, predicted, sequence.subgoals,
                               sequence.recovery)
    summary = scorer.summary("train-holdout")
    summary["selection"] = selection_score(summary)
    return summary


def warm_start(model: HAPFI, source: HAPFI) -> list[str]:
    """Copy a trained checkpoint's matching tensors (the language side, the heads) into a new model.

    Tensors of the same name and shape are copied. A head's first layer that reads F = [vision, text]
    where the source read F = [text] gets the source's weights for the text columns and keeps its own
    random initialisation for the vision columns: zeros there would pass no gradient back to the
    vision side, which then learns from the first update only through the fusion residuals. A text
    position table of another length (a goal+steps row from a goal row) gets the source's positions
    where both have them; positions beyond the source's keep their initialisation.
    Returns the names copied.
    """
    target, copied = model.state_dict(), []
    with torch.no_grad():
        for name, value in source.state_dict().items():
            if name not in target:
                continue
            if target[name].shape == value.shape:
                target[name].copy_(value)
            elif name.startswith("heads.") and target[name].dim() == 2 and \
                    target[name].shape[1] == value.shape[1] + model.config.vision_width:
                target[name][:, model.config.vision_width:].copy_(value)
            elif name.endswith("position_embeddings.weight") and target[name].shape[1:] == value.shape[1:]:
                shared = min(len(value), len(target[name]))
                target[name][:shared].copy_(value[:shared])
            else:
                continue
            copied.append(name)
    return copied


def score_replaced(out: Path, holdout_episodes: Sequence[Episode], rendered: bool, failure_rate: float,
                   device: str, camera: str = SELECTION_CAMERA, scene_style: str = DEFAULT_SCENE_STYLE,
                   training_camera: str = DEFAULT_CAMERA) -> dict | None:
    """The hold-out score of the checkpoint already in ``out`` (the one this run would replace), on the
    same hold-out episodes and renders (the run's ``scene_style`` and ``training_camera``), through the run's
    selection ``camera`` where its row reads RGB; None where there is none (or it does not load)."""
    if not (out / "model.safetensors").is_file():
        return None
    try:
        shipped, tokenizer, _ = load_checkpoint(out, device)
    except InvalidInput as error:
        print(f"not comparing with {out}: {error}")
        return None
    if shipped.config.uses_vision and not rendered:
        return None
    sources = holdout_sources(holdout_episodes, rendered, shipped.config.image_size, failure_rate,
                              selection_camera(camera, shipped.config.uses_rgb), scene_style=scene_style,
                              training_camera=resolve_camera(training_camera))
    return score_holdout(shipped, tokenizer, *sources, device)


def save_state(folder: Path, model: HAPFI, optimizer: torch.optim.Optimizer, epoch: int, best: float) -> None:
    """Resume state (no pickle): parameters and AdamW moments as safetensors, counters as JSON."""
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{name}": value.detach().contiguous() for name, value in model.state_dict().items()}
    names = {id(parameter): name for name, parameter in model.named_parameters()}
    steps = {}
    for group in optimizer.param_groups:
        for parameter in group["params"]:
            state = optimizer.state.get(parameter)
            if state:
                name = names[id(parameter)]
                tensors[f"exp_avg.{name}"] = state["exp_avg"].contiguous()
                tensors[f"exp_avg_sq.{name}"] = state["exp_avg_sq"].contiguous()
                steps[name] = float(state["step"])
    save_file(tensors, str(folder / "state.safetensors"))
    (folder / "state.json").write_text(json.dumps({"epoch": epoch, "best": best, "steps": steps}))


def load_state(folder: Path, model: HAPFI, optimizer: torch.optim.Optimizer) -> tuple[int, float]:
    tensors = load_file(str(folder / "state.safetensors"))
    meta = read_json_object((folder / "state.json").read_text(), str(folder / "state.json"))
    model.load_state_dict({name[6:]: value for name, value in tensors.items() if name.startswith("model.")})
    parameters = dict(model.named_parameters())
    for name, step in meta["steps"].items():
        optimizer.state[parameters[name]] = {
            "step": torch.tensor(step), "exp_avg": tensors[f"exp_avg.{name}"],
            "exp_avg_sq": tensors[f"exp_avg_sq.{name}"]}
    return int(meta["epoch"]), float(meta["best"])


def plot_log(log_path: Path, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    epochs = [row["epoch"] for row in rows]
    figure, (left, right) = plt.subplots(1, 2, figsize=(9, 3.5))
    left.plot(epochs, [row["train_loss"] for row in rows], marker="o")
    left.set(xlabel="epoch", ylabel="train loss", title="loss")
    for key in ("actions", "objects", "receptacles", "total", "recovery_total"):
        if all(key in row["holdout"] for row in rows):
            right.plot(epochs, [row["holdout"][key] for row in rows], marker="o", label=key.replace("_", " "))
    right.set(xlabel="epoch", ylabel="% (train hold-out)", title="hold-out accuracy")
    right.legend()
    figure.tight_layout()
    figure.savefig(out, dpi=100)
    plt.close(figure)


def setup_distributed(device: str) -> tuple[int, int, str]:
    """Join the torchrun process group when there is one; returns (rank, world size, device)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, device
    backend = "nccl" if device.startswith("cuda") else "gloo"
    dist.init_process_group(backend)
    rank = dist.get_rank()
    if device.startswith("cuda"):
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
        torch.cuda.set_device(device)
    return rank, world, device


def native_bf16(device: str) -> bool:
    """Whether bfloat16 autocast is fast on ``device``: always on a GPU, on a CPU only with AVX512-BF16 or AMX."""
    return not device.startswith("cpu") or torch.ops.mkldnn._is_mkldnn_bf16_supported()


@dataclass(frozen=True)
class Processes:
    """Where this process trains: its rank of ``world`` processes, its device, and whether it autocasts to
    bfloat16."""

    rank: int
    world: int
    device: str
    bf16: bool


def check_frame_inputs(options: TrainOptions) -> None:
    """``--frame-dropout`` is a share and applies to rows that read RGB; ``--selection-camera`` and ``--camera``
    are cameras outside the held-out family, ``--scene-style`` a training style, ``--frame-cache-dir`` a folder the
    frame cache can be written to (checked before any data loads)."""
    reads_rgb = HAPFIConfig(row=options.row).uses_rgb
    if not 0.0 <= options.frame_dropout <= 1.0:
        raise InvalidInput(f"--frame-dropout takes a share between 0 and 1, got {options.frame_dropout}")
    if options.frame_dropout and not reads_rgb:
        raise InvalidInput(f"--frame-dropout replaces RGB frames, which row {options.row!r} does not read")
    selection_camera(options.selection_camera, reads_rgb)
    refuse_heldout(resolve_camera(options.camera), "--camera of hapfi train")
    episode_scene_styles(options.scene_style, 0, options.seed)
    if options.frame_cache_dir:
        FrameStore(options.frame_cache_dir)  # a folder it can write to


def start_processes(options: TrainOptions) -> Processes:
    """Check the options that need no data, join the torchrun group when there is one, choose bfloat16."""
    if options.row not in ROWS:
        raise ValueError(f"row must be one of {ROWS}")
    check_closed_loop(options)
    check_frame_inputs(options)
    rank, world, device = setup_distributed(options.device)
    bf16 = options.bf16 and native_bf16(device)
    if options.bf16 and not bf16 and is_main():
        print("warning: --bf16 ignored: this CPU has no native bfloat16 (AVX512-BF16 or AMX), where bfloat16 "
              "autocast runs several times slower than float32 (5x or more, measured on an AVX2 machine); "
              "training in float32", file=sys.stderr)
    if options.closed_loop_episodes and world > 1:
        raise InvalidInput("closed-loop states (--closed-loop-episodes) are collected in one process: "
                           "run without torchrun")
    return Processes(rank, world, device, bf16)


def build_model(options: TrainOptions, train_episodes: Sequence[Episode], device: str) -> tuple[HAPFI, Any, set[str]]:
    """(model, tokenizer, the tensors ``--init-from`` started): the row's config with the overrides, the
    tokenizer of ``--init-from`` or one trained on the instructions, and the new model (its language side and
    heads copied from ``--init-from``)."""
    overrides = read_json_object(options.overrides, "--overrides") if options.overrides else {}
    steps_tokens = {"max_instruction_tokens": STEPS_INSTRUCTION_TOKENS} if options.instructions == "goal+steps" else {}
    config = preset_config(options.preset, options.row, **{"navigate_target": options.navigate_target,
                                                          "instructions": options.instructions, **steps_tokens,
                                                          **overrides})
    source = None
    if options.init_from:
        source, tokenizer, _ = load_checkpoint(options.init_from)
        if source.config.navigate_target != options.navigate_target:
            raise InvalidInput(f"{options.init_from} learned the {source.config.navigate_target!r} Navigate "
                               f"convention, this run trains {options.navigate_target!r}")
        if source.config.instructions != options.instructions and is_main():
            print(f"{options.init_from} read the instruction as {source.config.instructions!r}, this run trains "
                  f"{options.instructions!r}: its tokenizer is kept (words it never met fall back to pieces) and "
                  f"its text positions are copied where both have them")
        if "subgoal_words" not in overrides:
            config.subgoal_words = source.config.subgoal_words  # the history spelled as its text side learned it
    else:
        tokenizer = train_tokenizer(sorted({instruction_text(episode.instruction, episode.step_instructions,
                                                             config.instructions) for episode in train_episodes}))
    config.text_vocab_size = tokenizer.get_vocab_size()
    model = HAPFI(config).to(device)
    warm: set[str] = set()
    if source is not None:
        copied = warm_start(model, source.to(device))
        warm = {name for name in copied if not name.startswith("heads.")}
        if is_main():
            print(f"started from {options.init_from}: {len(copied)} tensors copied (its tokenizer kept)")
    return model, tokenizer, warm


def make_optimizer(options: TrainOptions, model: HAPFI, warm: set[str]) -> torch.optim.Optimizer:
    """AdamW: ``lr`` for the tensors ``--init-from`` started, ``vision_lr`` (default ``lr``) for the rest."""
    vision_lr = options.vision_lr or options.lr
    return model.configure_optimizer(options.lr, options.weight_decay,
                                     lr_of=lambda name: options.lr if name in warm else vision_lr)


def data_sources(options: TrainOptions, model: HAPFI, train_episodes: Sequence[Episode],
                 holdout_episodes: Sequence[Episode], device: str,
                 progress: bool) -> tuple[SequenceSource, SequenceSource, SequenceSource | None]:
    """(training, hold-out, hold-out through the selection camera or None) sequences: rendered for a visual
    row or ``--synthetic``, their frames cached where the RGB encoder does not train (on disk with
    ``frame_cache_dir``), the closed-loop states added to the training side."""
    config = model.config
    rendered = config.uses_vision or options.synthetic
    cache_model = model if config.uses_vision and (config.freeze_rgb or not config.uses_rgb) else None
    store = FrameStore(options.frame_cache_dir) if options.frame_cache_dir and cache_model is not None else None
    camera = resolve_camera(options.camera)
    train_source = SequenceSource(train_episodes, rendered, config.image_size, options.failure_rate,
                                  cache_model, cache_seed=options.seed, progress=progress, camera=camera,
                                  scene_style=options.scene_style, store=store)
    if options.closed_loop_episodes:
        train_source.add(closed_loop_sequences(options, train_episodes, config.image_size, cache_model, device,
                                               progress, keep_refused=config.refusal_input, store=store))
    return (train_source, *holdout_sources(holdout_episodes, rendered, config.image_size,
                                           options.holdout_failure_rate,
                                           selection_camera(options.selection_camera, config.uses_rgb),
                                           cache_model, progress, options.scene_style, camera, store))


def frame_dropout(options: TrainOptions, model: HAPFI, cached: bool) -> FrameDropout | None:
    """The run's ``FrameDropout`` (None without ``--frame-dropout``), its frames encoded where E^O is ``cached``."""
    if not options.frame_dropout:
        return None
    dropout = FrameDropout(options.frame_dropout, options.seed, model.config.image_size)
    if cached:
        dropout.encode_with(model)
    return dropout


def lr_schedule(optimizer: torch.optim.Optimizer, source: SequenceSource, options: TrainOptions,
                start_epoch: int) -> torch.optim.lr_scheduler.LambdaLR:
    """``warmup_cosine`` over every update of the run, already at ``start_epoch``'s first one."""
    batches_per_epoch = sum(1 for _ in episode_batches(len(source), source.steps, options.batch_steps, None))
    total_updates = max(1, batches_per_epoch * options.epochs)
    done = start_epoch * batches_per_epoch
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda update: warmup_cosine(done + update, total_updates))


def epoch_loader(source: SequenceSource, options: TrainOptions, epoch: int, config, tokenizer,
                 processes: Processes, dropout: FrameDropout | None = None) -> torch.utils.data.DataLoader:
    """This rank's batches of ``epoch``, shuffled from the seed and the epoch (rendered in a worker), the
    frames of ``dropout``'s share of them replaced."""
    rng = np.random.default_rng(options.seed * 7919 + epoch)
    batches = list(episode_batches(len(source), source.steps, options.batch_steps, rng))
    dataset = BatchDataset(source, batches, options.seed * 104_729 + epoch, config, tokenizer, processes.rank,
                           processes.world, dropout, epoch)
    return torch.utils.data.DataLoader(dataset, batch_size=None, shuffle=False,
                                       num_workers=1 if source.rendered and source.cached is None else 0)


def train_epoch(trainable: torch.nn.Module, model: HAPFI, optimizer: torch.optim.Optimizer,
                schedule: torch.optim.lr_scheduler.LambdaLR, loader: torch.utils.data.DataLoader,
                options: TrainOptions, processes: Processes, description: str) -> dict[str, float]:
    """One pass over ``loader``, an update per batch; the epoch's ``train_loss``, ``samples_per_s`` and
    ``epoch_s`` (and ``train_task_loss`` with task heads) as the log records them."""
    world, device = processes.world, processes.device
    model.train()
    started, seen, loss_sum, task_sum = time.time(), 0, 0.0, 0.0
    bar = tqdm(loader, desc=description, disable=not (options.progress and is_main()), unit="batch")
    for batch, global_steps in bar:
        batch = batch.to(device)
        with torch.autocast(device.split(":")[0], dtype=torch.bfloat16, enabled=processes.bf16):
            logits = trainable(batch)
        logits = {name: value.float() for name, value in logits.items()}
        weights = None
        if options.recovery_weight != 1.0:
            weights = 1.0 + (options.recovery_weight - 1.0) * batch.recovery.to(torch.float32)
        loss = subgoal_loss(logits, batch.targets, global_steps / world, weights)
        if model.config.aux_task_weight:
            auxiliary = task_loss(logits, batch.task_targets, batch.episode_of_step, global_steps / world)
            task_sum += auxiliary.item() * global_steps / world
            loss = loss + model.config.aux_task_weight * auxiliary
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        schedule.step()
        seen += global_steps
        loss_sum += loss.item() * global_steps / world
        bar.set_postfix(loss=f"{loss_sum / max(seen / world, 1):.3f}")
    elapsed = time.time() - started
    losses = {"train_loss": loss_sum / max(seen / world, 1), "samples_per_s": seen / elapsed, "epoch_s": elapsed}
    if model.config.aux_task_weight:  # train_loss includes it times the weight
        losses["train_task_loss"] = task_sum / max(seen / world, 1)
    return losses


def describe_epoch(record: dict) -> str:
    """The line printed after each epoch."""
    holdout = record["holdout"]
    recovery = (f", recovery {holdout['recovery_total']:.2f} % of {holdout['recovery_steps']}"
                if holdout.get("recovery_steps") else "")
    seen = holdout.get("camera")
    camera = ""
    if seen is not None:
        seen_recovery = f", recovery {seen['recovery_total']:.2f} %" if seen.get("recovery_steps") else ""
        camera = (f"; through the {seen['name']} camera total {seen['total']:.2f} %{seen_recovery}; "
                  f"plain selection {holdout['plain_selection']:.2f}, combined")
    return (f"epoch {record['epoch']}: loss {record['train_loss']:.4f}, {record['samples_per_s']:.0f} steps/s, "
            f"hold-out total {holdout['total']:.2f} % (actions {holdout['actions']:.2f}, "
            f"objects {holdout['objects']:.2f}, receptacles {holdout['receptacles']:.2f}){recovery}{camera}, "
            f"selection {holdout['selection']:.2f}")


class CheckpointKeeper:
    """What a run leaves in ``out``: the checkpoint of its best epoch by hold-out selection, unless the one
    already there scores better on the same hold-out (then that stays and this run logs to ``NOT_KEPT_LOG``);
    its log and plot; the resume state of each finished epoch (``state_folder``), removed at the end."""

    def __init__(self, out: Path, best: float) -> None:
        self.out, self.best = out, best
        self.kept_log, self.other_log = out / "train_log.jsonl", out / NOT_KEPT_LOG
        #: Whether this run's checkpoint is the one in out (it is once it saves).
        self.kept = not self.other_log.exists()
        #: The hold-out score of the checkpoint this run would replace (a fresh run's only).
        self.replaced: dict | None = None

    def start_afresh(self, replaced: dict | None) -> None:
        """A run from its first epoch: the last run's logs go; ``replaced`` (``score_replaced``) is the score to
        beat, None where there is no checkpoint in ``out``."""
        self.kept = True
        self.other_log.unlink(missing_ok=True)
        (self.out / NOT_KEPT_PLOT).unlink(missing_ok=True)
        self.replaced = replaced
        if replaced is not None:
            self.best, self.kept = replaced["selection"], False
            print(f"the checkpoint in {self.out} scores {replaced['selection']:.2f} (selection) on this hold-out: "
                  "it is replaced only by a better epoch")
        else:
            self.kept_log.unlink(missing_ok=True)

    def end_epoch(self, record: dict, model: HAPFI, tokenizer, optimizer: torch.optim.Optimizer,
                  metadata: dict, save_epochs: bool) -> None:
        """Log the epoch's ``record``; keep its checkpoint where it is the best (and under ``epoch_folder`` with
        ``save_epochs``); save the resume state; redraw the plot."""
        with (self.kept_log if self.kept else self.other_log).open("a") as log:
            log.write(json.dumps(record) + "\n")
        print(describe_epoch(record))
        epoch, selection = record["epoch"], record["holdout"]["selection"]
        if save_epochs:
            save_checkpoint(epoch_folder(self.out, epoch), model, tokenizer, metadata)
        if selection > self.best:
            self.best = selection
            save_checkpoint(self.out, model, tokenizer, metadata)
            if not self.kept:  # this run's log now describes the checkpoint in out
                self.other_log.replace(self.kept_log)
                (self.out / NOT_KEPT_PLOT).unlink(missing_ok=True)
                self.kept = True
        save_state(state_folder(self.out), model, optimizer, epoch, self.best)
        plot_log(self.kept_log if self.kept else self.other_log,
                 self.out / ("training.png" if self.kept else NOT_KEPT_PLOT))

    def finish(self) -> None:
        shutil.rmtree(state_folder(self.out), ignore_errors=True)
        if not self.kept:
            print(f"no epoch beat the checkpoint already in {self.out}: it stays, this run's log is {self.other_log}")


def train(options: TrainOptions) -> dict:
    """Train one row; writes the best checkpoint, train_log.jsonl and training.png into ``options.out``."""
    processes = start_processes(options)
    device, world = processes.device, processes.world
    out = Path(options.out)
    torch.manual_seed(options.seed)
    train_episodes, holdout_episodes = run_episodes(options.alfred_dir, options.navigate_target, options.limit,
                                                    options.seed, options.holdout_fraction)
    model, tokenizer, warm = build_model(options, train_episodes, device)
    optimizer = make_optimizer(options, model, warm)
    start_epoch, best = 0, -1.0
    if options.resume and (state_folder(out) / "state.json").exists():
        start_epoch, best = load_state(state_folder(out), model, optimizer)
    trainable = StepModel(model)
    if world > 1:
        trainable = torch.nn.parallel.DistributedDataParallel(trainable)
    train_source, holdout_source, seen_source = data_sources(options, model, train_episodes, holdout_episodes,
                                                             device, options.progress and is_main())
    dropout = frame_dropout(options, model, cached=train_source.cached is not None)
    schedule = lr_schedule(optimizer, train_source, options, start_epoch)
    config = model.config
    if is_main():
        out.mkdir(parents=True, exist_ok=True)
        print(f"training row {config.row} ({config.preset}) on {len(train_episodes)} episodes "
              f"({sum(len(e.steps) for e in train_episodes)} steps), hold-out {len(holdout_episodes)} episodes, "
              f"{sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters, {world} process(es)")
    keeper = CheckpointKeeper(out, best)
    if start_epoch == 0 and is_main():
        keeper.start_afresh(score_replaced(out, holdout_episodes, train_source.rendered,
                                           options.holdout_failure_rate, device, options.selection_camera,
                                           options.scene_style, options.camera))
    for epoch in range(start_epoch, options.epochs):
        loader = epoch_loader(train_source, options, epoch, config, tokenizer, processes, dropout)
        losses = train_epoch(trainable, model, optimizer, schedule, loader, options, processes,
                             f"epoch {epoch + 1}/{options.epochs}")
        if is_main():
            holdout = score_holdout(model, tokenizer, holdout_source, seen_source, device)
            record = {"epoch": epoch + 1, **losses, "holdout": holdout}
            metadata = {"training": {**asdict(options), "bf16": processes.bf16, "epoch": epoch + 1,
                                     "holdout": holdout, "replaced": keeper.replaced, "world_size": world,
                                     "object_classes": len(OBJECTS)}}
            keeper.end_epoch(record, model, tokenizer, optimizer, metadata, options.save_epochs)
        if world > 1:
            dist.barrier()
    if is_main():
        keeper.finish()
    if world > 1:
        dist.destroy_process_group()
    return {"best_holdout_selection": keeper.best, "out": str(out)}


def warmup_cosine(update: int, total: int, warmup_fraction: float = 0.05) -> float:
    warmup = max(1, int(total * warmup_fraction))
    if update < warmup:
        return (update + 1) / warmup
    progress = min(1.0, (update - warmup) / max(1, total - warmup))
    return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress))
