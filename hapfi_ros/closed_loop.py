"""Closed-loop rollouts: a planner drives ``executor.EpisodeRun`` through whole episodes, scored by task success.

Above the ALFRED simulator (``alfred.executor``), the model and the streaming planner: the harness that joins
them. Planners (``make_closed_loop_planner``):
- a HAPFI checkpoint, closed loop: at each step it gets the frame and detections that the executor rendered
  of the state its own sub-goals led to, and its sub-goal history is what it chose itself and the executor
  carried out (a refused sub-goal stays out of it and is not proposed again until one succeeds), through
  ``streaming.StreamingPlanner`` as on the robot; the episodes of a batch share one forward
  per step (``streaming.step_together``). Language-only rows read no frames (none are rendered for them);
- ``film`` / ``oracle-template``: FILM's template plan (``baselines.template_plan``) of the classifier's
  / ALFRED's task arguments, executed in order and never re-planned (Stop past its end);
- ``expert``: ALFRED's plan replayed open loop: it never sees a failure, so it fails with most of them.

Each episode ends with its ``EpisodeRun.outcome``; :mod:`hapfi_ros.evaluation.outcomes` scores them.
"""

from __future__ import annotations

import multiprocessing
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, TypeVar

from hapfi_ros.alfred.trajectories import Episode
from hapfi_ros.errors import InvalidInput
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.training.baselines import TEMPLATE_PLANNERS, make_template_planner, template_plan

if TYPE_CHECKING:
    from hapfi_ros.alfred.executor import EpisodeRun
    from hapfi_ros.alfred.synth import Appearance

EXPERT = "expert"
CLOSED_LOOP_PLANNERS = (*TEMPLATE_PLANNERS, EXPERT)
#: Episodes run side by side (one batched forward per step for a checkpoint).
BATCH_EPISODES = 32
STOP = SubGoal("Stop")
Result = TypeVar("Result")
_chunk_work: Callable[[int], object] | None = None  # what the forked workers of ``in_workers`` run


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


def _run_chunk(index: int) -> object:
    return _chunk_work(index)


def in_workers(work: Callable[[int], Result], count: int, workers: int = 1) -> Iterator[Result]:
    """``work(0)``, ..., ``work(count - 1)``, yielded in that order; with ``workers`` > 1 in as many forked
    processes of one torch thread each (they inherit the loaded model and episodes; what ``work`` returns is
    pickled back). On 2 shared cores two one-thread processes beat one process of two threads several times
    over (OpenMP threads wait for a busy core; docs/performance.md). Where this process has started CUDA,
    which a forked child cannot use, or runs torch on more than one thread (a child forked after libgomp's
    thread pool started can wait for ever: seen with ``benchmarks/run_all.py``), everything runs here: give
    the process one thread (``hapfi rollout`` does; a training: ``OMP_NUM_THREADS=1``) to share the work out."""
    global _chunk_work
    if workers < 1:
        raise InvalidInput(f"workers must be at least 1, got {workers}")
    torch = sys.modules.get("torch")
    if workers == 1 or count <= 1 or (torch is not None and (torch.cuda.is_initialized()
                                                              or torch.get_num_threads() > 1)):
        yield from map(work, range(count))
        return
    _chunk_work = work
    try:
        with multiprocessing.get_context("fork").Pool(min(workers, count), initializer=_one_thread) as pool:
            yield from pool.imap(_run_chunk, range(count))
    finally:
        _chunk_work = None


class ClosedLoopPlanner(Protocol):
    """A planner run closed loop over a batch of episodes."""

    name: str
    #: Whether it reads the frames (only then are they rendered).
    uses_frames: bool

    def begin(self, episodes: Sequence[Episode]) -> None:
        """New batch: episode ``i`` of ``episodes`` is index ``i`` below."""

    def plan(self, indices: Sequence[int], runs: Sequence[EpisodeRun]) -> list[SubGoal]:
        """The next sub-goal of each episode ``indices[k]``, whose run is ``runs[k]``."""

    def executed(self, index: int, subgoal: SubGoal, success: bool, reason: str = "") -> None:
        """Episode ``index`` executed ``subgoal``; ``success`` False: it was refused (a precondition failed),
        ``reason`` says why (a word of ``refusals.REFUSALS``)."""


@dataclass
class PlanReplay:
    """A fixed plan per episode, executed in order whatever happens (Stop past its end)."""

    name: str
    plan_of: Callable[[Episode], list[SubGoal]]
    uses_frames: bool = False
    #: ALFRED's instance of each plan step (``Step.target``; the expert's replay), else none.
    targets_of: Callable[[Episode], list[str]] | None = None
    plans: list[list[SubGoal]] = field(default_factory=list, repr=False)
    targets: list[list[str]] = field(default_factory=list, repr=False)

    def begin(self, episodes: Sequence[Episode]) -> None:
        self.plans = [self.plan_of(episode) for episode in episodes]
        self.targets = [self.targets_of(episode) if self.targets_of else [] for episode in episodes]

    def target(self, index: int, step: int) -> str:
        """The instance hint of episode ``index``'s step ``step`` ("" where none)."""
        return self.targets[index][step] if step < len(self.targets[index]) else ""

    def plan(self, indices: Sequence[int], runs: Sequence[EpisodeRun]) -> list[SubGoal]:
        return [self.plans[index][run.steps] if run.steps < len(self.plans[index]) else STOP
                for index, run in zip(indices, runs, strict=True)]

    def executed(self, index: int, subgoal: SubGoal, success: bool, reason: str = "") -> None:
        """A fixed plan does not listen."""


class CheckpointRollout:
    """A HAPFI checkpoint closed loop: one ``StreamingPlanner`` per episode, one batched forward per step on
    ``engine`` (``engines.ENGINES``, loaded once: forked workers inherit it)."""

    def __init__(self, folder: str, device: str = "cpu", history_length: int | None = None,
                 engine: str = "torch") -> None:
        from hapfi_ros.model.checkpoint import load_checkpoint
        from hapfi_ros.model.engines import load_engine

        self.model, self.tokenizer, _ = load_checkpoint(folder, device)
        self.engine = load_engine(engine, self.model, folder, device)
        self.name = str(folder)
        self.device = device
        self.history_length = history_length
        self.uses_frames = self.model.config.uses_vision
        self.planners: list = []

    @property
    def config(self):
        return self.model.config

    def begin(self, episodes: Sequence[Episode]) -> None:
        from hapfi_ros.streaming import StreamingPlanner

        self.planners = [StreamingPlanner(self.model, self.tokenizer, self.history_length, self.device,
                                          engine=self.engine) for _ in episodes]
        for planner, episode in zip(self.planners, episodes, strict=True):
            planner.reset(episode.instruction, episode.step_instructions)

    def plan(self, indices: Sequence[int], runs: Sequence[EpisodeRun]) -> list[SubGoal]:
        from hapfi_ros.streaming import PlannerInput, step_together

        frames = []
        for run in runs:
            if self.uses_frames:
                observation = run.observation()
                message = observation.detections
                frames.append(PlannerInput(observation.image, message["detections"], message["width"],
                                           message["height"]))
            else:
                frames.append(PlannerInput())
        return [prediction.subgoal for prediction in step_together([self.planners[i] for i in indices], frames)]

    def executed(self, index: int, subgoal: SubGoal, success: bool, reason: str = "") -> None:
        self.planners[index].executed(subgoal, success, reason)


def make_closed_loop_planner(checkpoint: str | None = None, planner: str | None = None,
                             classifier: str | None = None, device: str = "cpu",
                             history_length: int | None = None, engine: str = "torch") -> ClosedLoopPlanner:
    """The checkpoint's planner (its step on ``engine``), or the named one of CLOSED_LOOP_PLANNERS."""
    if (checkpoint is None) == (planner is None):
        raise InvalidInput("give a HAPFI checkpoint or one of the planners " + ", ".join(CLOSED_LOOP_PLANNERS))
    if checkpoint is not None:
        return CheckpointRollout(checkpoint, device, history_length, engine)
    if planner == EXPERT:
        return PlanReplay(EXPERT, lambda episode: episode.subgoals,
                          targets_of=lambda episode: [step.target for step in episode.steps])
    if planner not in TEMPLATE_PLANNERS:
        raise InvalidInput(f"unknown planner {planner!r}; expected one of {', '.join(CLOSED_LOOP_PLANNERS)}")
    templates = make_template_planner(planner, classifier)
    return PlanReplay(planner, lambda episode: template_plan(templates.arguments(episode)))


def rollout(episodes: Sequence[Episode], planner: ClosedLoopPlanner, seed: int = 0, failure_rate: float = 0.0,
            scene_objects: dict[str, list[str]] | None = None, size: int = 300,
            batch_episodes: int = BATCH_EPISODES, progress: bool = True,
            finished: Callable[[dict], None] | None = None, appearance: Appearance | None = None,
            workers: int = 1, world: str | None = None) -> list[dict]:
    """Run every episode closed loop to Stop or its step limit; the ``EpisodeRun.outcome`` of each.
    ``finished`` is given every run's ``trace`` in episode order (e.g. to write it); ``appearance``: what the
    frames look like (``synth.Appearance``: the camera); ``workers`` > 1: the batches of ``batch_episodes``
    are shared out to that many processes (``in_workers``), each batch run as in one process; ``world``:
    ``scene_world.WORLDS`` (None: the scene world where the episode carries its scene); the expert's replay goes
    to ALFRED's instances (``Step.target``)."""
    from tqdm import tqdm

    from hapfi_ros.alfred.executor import EpisodeRun

    if batch_episodes < 1:
        raise InvalidInput(f"episodes per batch must be at least 1, got {batch_episodes}")
    chunks = [episodes[start:start + batch_episodes] for start in range(0, len(episodes), batch_episodes)]

    def run_chunk(index: int) -> list[tuple[dict, dict | None]]:
        chunk = chunks[index]
        runs = [EpisodeRun(episode, seed, failure_rate, scene_objects, size, appearance=appearance, world=world)
                for episode in chunk]
        planner.begin(chunk)
        active = list(range(len(runs)))
        while active:
            subgoals = planner.plan(active, [runs[index] for index in active])
            for index, subgoal in zip(active, subgoals, strict=True):
                target = planner.target(index, runs[index].steps) if isinstance(planner, PlanReplay) else ""
                report = runs[index].execute(subgoal, target)
                planner.executed(index, subgoal, report["success"], report.get("reason", ""))
            active = [index for index in active if not runs[index].done]
        return [(run.outcome(), None if finished is None else run.trace()) for run in runs]

    outcomes = []
    with tqdm(total=len(episodes), desc=f"rollout {planner.name}", unit="episode", disable=not progress) as bar:
        for results in in_workers(run_chunk, len(chunks), workers):
            for outcome, trace in results:
                outcomes.append(outcome)
                if finished is not None:
                    finished(trace)
            bar.update(len(results))
    return outcomes
