"""DAgger for HAPFI: the states a planner reaches closed loop on train episodes, labelled by the oracle.

Teacher forcing only shows the planner the expert's path: its sub-goal history is always the expert's and
its frames are those of the expert's states (with ``hapfi synth``'s injected failures as the only detours),
so a closed-loop planner that goes wrong once meets states it never trained on. DAgger (dataset
aggregation, Ross et al. 2011) rolls the planner itself out, here a HAPFI checkpoint driving the symbolic
executor (``closed_loop.CheckpointRollout`` on ``executor.EpisodeRun``, with injected failures), and labels
every state it reaches with the correct next sub-goal from the world state and the expert plan
(``correction.Oracle``). Each episode becomes a ``StepSequence`` of the frames and detections the planner
saw, the sub-goals it executed as its history and the oracle's labels as targets, to be trained on beside
the expert episodes. An episode ends at the planner's Stop, at its step limit, or where the oracle cannot
label the world (the planner changed it off the expert's path). After ``MAX_DISAGREEMENTS`` steps in a row
where the planner did not do what the oracle said, the oracle's label is executed in the planner's place
(DAgger's mixture of expert and learner): the run goes on, so the states after a planner's own detour (a
wrong first Navigate, a receptacle opened on the way) are collected, not only its first steps. A refused sub-goal
(a precondition failed: the world is unchanged) leaves the history as ``StreamingPlanner`` leaves it, so every
history is one that the planner can have. For a row that reads no refusals the state it was planned in is kept
once, overwritten by the next step (the same input); with ``keep_refused`` (a row with ``refusal_input``, which
reads the refused sub-goals and their reasons after the history) every state is kept, with the reason.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from tqdm import tqdm

from hapfi_ros.alfred.correction import ExpertPath, Oracle
from hapfi_ros.alfred.executor import EpisodeRun
from hapfi_ros.alfred.synth import Appearance, load_scene_objects
from hapfi_ros.alfred.trajectories import Episode
from hapfi_ros.closed_loop import BATCH_EPISODES, CheckpointRollout, in_workers
from hapfi_ros.subgoal import SubGoal
from hapfi_ros.training.dataset import StepSequence

#: Consecutive steps where the planner's sub-goal differs from the label after which the label is executed instead.
MAX_DISAGREEMENTS = 3


@dataclass
class Trace:
    """One episode being collected: its run, the oracle, what the planner saw and did, the labels."""

    run: EpisodeRun
    oracle: Oracle
    labels: list[SubGoal] = field(default_factory=list)
    executed: list[SubGoal] = field(default_factory=list)
    recovery: list[bool] = field(default_factory=list)
    images: list = field(default_factory=list)
    detections: list[dict] = field(default_factory=list)
    #: Per step, why the executed sub-goal was refused (None: carried out); ``StepSequence.refusals``.
    refusals: list[str | None] = field(default_factory=list)
    #: Keep the states in which a refused sub-goal was planned (for a row that reads the refusals).
    keep_refused: bool = False
    #: Steps in a row, up to the last, where the planner did not do the label.
    disagreements: int = 0

    def record(self, label: SubGoal, subgoal: SubGoal) -> dict:
        """Step n: the frame seen, the oracle's label and the sub-goal executed (the planner's, or the label
        after ``MAX_DISAGREEMENTS`` steps in a row off it), then executed: the run's report.
        A recovery step is one off the expert's path (world or place) or right after an injected failure.

        A refused sub-goal (a report with a reason) joins no history, as in ``StreamingPlanner``. Unless
        ``keep_refused``, the state it was planned in is recorded once, overwritten by the next step (the same
        world, frame and history)."""
        run = self.run
        if run.steps_taken and "reason" in run.steps_taken[-1] and not self.keep_refused:
            for kept in (self.recovery, self.labels, self.executed, self.images, self.detections, self.refusals):
                kept.pop()  # the last step was refused: this one replaces it
        if self.disagreements >= MAX_DISAGREEMENTS:
            subgoal = label
        observation = run.observation()
        struck = bool(run.steps_taken) and "failure" in run.steps_taken[-1]
        self.recovery.append(struck or not self.oracle.path.on_path(run.executor))
        self.labels.append(label)
        self.executed.append(subgoal)
        self.images.append(observation.image)
        self.detections.append(observation.detections)
        self.disagreements = self.disagreements + 1 if subgoal != label else 0
        report = run.execute(subgoal)
        self.refusals.append(report.get("reason", "") if not report["success"] else None)
        return report

    def sequence(self) -> StepSequence:
        episode = self.run.episode
        refusals = self.refusals if self.keep_refused and any(reason is not None for reason in self.refusals) else None
        return StepSequence(episode.episode_id, episode.task_type, episode.instruction, self.labels, self.recovery,
                            self.images, self.detections, history=self.executed,
                            pddl_params=episode.pddl_params, step_instructions=episode.step_instructions,
                            refusals=refusals)


@dataclass
class Collection:
    """What ``collect`` gathered: one sequence per episode, how many episodes the oracle cut, the time taken."""

    sequences: list[StepSequence]
    episodes: int
    cut: int
    seconds: float

    @property
    def states(self) -> int:
        return sum(len(sequence.subgoals) for sequence in self.sequences)


def collect(planner: CheckpointRollout, episodes: Sequence[Episode], seed: int = 0, failure_rate: float = 0.5,
            scene_objects: dict[str, list[str]] | None = None, batch_episodes: int = BATCH_EPISODES,
            size: int | None = None, progress: bool = False, workers: int | None = None,
            appearances: Sequence[Appearance] | None = None, keep_refused: bool = False) -> Collection:
    """Roll ``planner`` out closed loop on ``episodes`` (frames of ``size`` pixels, default the planner's image
    size, looking as ``appearances`` says, one per episode, default the frames as drawn) and label every state
    it reaches (``keep_refused``: also those a refused sub-goal was planned in, ``Trace``); the batches are
    shared out to ``workers`` processes of one torch thread (``closed_loop.in_workers``; default one per CPU
    core), the same sequences as in one."""
    started = time.time()
    scene_objects = load_scene_objects() if scene_objects is None else scene_objects
    size = planner.config.image_size if size is None else size
    appearances = [Appearance()] * len(episodes) if appearances is None else list(appearances)
    if len(appearances) != len(episodes):
        raise ValueError(f"{len(appearances)} appearances for {len(episodes)} episodes")
    starts = range(0, len(episodes), batch_episodes)
    chunks = [list(zip(episodes[start:start + batch_episodes], appearances[start:start + batch_episodes],
                       strict=True)) for start in starts]
    workers = (os.cpu_count() or 1) if workers is None else workers

    def collect_chunk(number: int) -> tuple[list[StepSequence], int]:
        chunk, cut = chunks[number], 0
        traces = [Trace(EpisodeRun(episode, seed, failure_rate, scene_objects, size, appearance=appearance),
                        Oracle(ExpertPath.of(episode, seed, scene_objects)), keep_refused=keep_refused)
                  for episode, appearance in chunk]
        planner.begin([episode for episode, _ in chunk])
        active = list(range(len(traces)))
        while active:
            labels = {index: traces[index].oracle.label(traces[index].run.executor) for index in active}
            cut += sum(label is None for label in labels.values())
            active = [index for index in active if labels[index] is not None]
            if not active:
                break
            subgoals = planner.plan(active, [traces[index].run for index in active])
            for index, subgoal in zip(active, subgoals, strict=True):
                trace = traces[index]
                report = trace.record(labels[index], subgoal)
                planner.executed(index, trace.executed[-1], report["success"], report.get("reason", ""))
            active = [index for index in active if not traces[index].run.done]
        return [trace.sequence() for trace in traces if trace.labels], cut

    sequences, cut = [], 0
    with tqdm(total=len(episodes), desc=f"closed loop {planner.name}", unit="episode", disable=not progress) as bar:
        for number, (collected, chunk_cut) in enumerate(in_workers(collect_chunk, len(chunks), workers)):
            sequences += collected
            cut += chunk_cut
            bar.update(len(chunks[number]))
    return Collection(sequences, len(episodes), cut, time.time() - started)
