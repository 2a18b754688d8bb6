"""Issue 29 item 4: the small planner step on other engines, against torch eager and the FLOP ideal.

The shipped full row (``models/hapfi-full``, l = 4) steps the bundled bags with the product's
``StreamingPlanner``, one engine object per candidate (``StreamingPlanner(..., engine=...)``):

- ``torch``: ``engines.TorchStep``, the model itself (eager);
- ``compile``: ``CompiledStep`` below, ``torch.compile`` (inductor, weights frozen, text lengths dynamic) of
  the exported step, ``export.StepGraph``;
- ``onnxruntime``: the graphs written by ``export.export_onnx`` to a temporary folder and run by
  ``engines.OnnxRuntimeStep`` (only when onnx, onnxscript and onnxruntime are importable; said otherwise).

Everything around the step (tokenising, the input tensors, the history buffer) is ``step_together``'s. For each
torch thread count: every engine walks every step of the bags beside torch (teacher-forced history: the
expert's sub-goal executed after each step) and the predicted sub-goals and logits are compared; then the
engines and a square 2048 matmul are timed round-robin, as ``benchmarks/flops.py`` does, and measured / ideal
is the median over the rounds of step time x that round's matmul GFLOP/s / the step's FLOPs.

    .venv/bin/python benchmarks/engines.py [--quick] [--threads 1 2] [--engines compile onnxruntime]

Prints its figures and writes nothing (a candidate's study, not part of ``make bench``).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from common import SETTLE_S, bundled_episodes, describe_machine, machine
from torch.utils.flop_counter import FlopCounterMode

from hapfi_ros.alfred.synth import SyntheticEpisode
from hapfi_ros.model.checkpoint import load_checkpoint
from hapfi_ros.model.engines import (
    ONNX_FILE,
    OnnxRuntimeStep,
    StepEngine,
    StepInputs,
    TorchStep,
    step_inputs,
    step_outputs,
)
from hapfi_ros.model.export import StepGraph, export_onnx, random_step_inputs
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.heads import HEADS
from hapfi_ros.paths import find_shipped_model
from hapfi_ros.streaming import StreamingPlanner

HISTORY_LENGTH = 4
PEAK_SIZE = 2048


class CompiledStep:
    """The step as ``torch.compile`` (inductor, frozen weights) of ``StepGraph``; the text lengths dynamic.
    Compiled on construction, on random inputs of the row."""

    def __init__(self, model: HAPFI):
        import torch._inductor.config as inductor_config

        inductor_config.freezing = True
        config = model.config
        self.input_names, self.output_names = step_inputs(config), step_outputs(config)
        self.text_bounds = {"instruction": config.max_instruction_tokens,
                            "instruction_mask": config.max_instruction_tokens,
                            "subgoal_ids": config.max_subgoal_tokens, "subgoal_mask": config.max_subgoal_tokens}
        self.compiled = torch.compile(StepGraph(model).eval(), dynamic=None)
        self.config = config
        self.encode_instruction = TorchStep(model).encode_instruction
        self({name: value.numpy() for name, value in random_step_inputs(config, 1, 7, 11, seed=0).items()})

    def __call__(self, inputs: StepInputs) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        values = [torch.from_numpy(inputs[name]) for name in self.input_names]
        for name, value in zip(self.input_names, values, strict=True):
            if name in self.text_bounds:   # [CLS] and [SEP]: at least 2 tokens
                torch._dynamo.mark_dynamic(value, 1, min=2, max=self.text_bounds[name])
        with torch.inference_mode():
            outputs = {name: value.numpy() for name, value in zip(self.output_names, self.compiled(*values),
                                                                  strict=True)}
        current = outputs.pop("current", None)
        return outputs, current


def onnxruntime_step(model: HAPFI, checkpoint: Path, threads: int, folder: Path) -> OnnxRuntimeStep:
    """The graphs exported by ``export_onnx`` into ``folder`` (once) and run by ONNX Runtime on ``threads``."""
    if not (folder / ONNX_FILE).exists():
        export_onnx(model, checkpoint, folder)
    return OnnxRuntimeStep(folder, model.config, threads)


def missing_onnx_modules() -> list[str]:
    return [name for name in ("onnx", "onnxscript", "onnxruntime") if importlib.util.find_spec(name) is None]


def frame_of(step) -> tuple:
    return step.image, step.detections["detections"], step.detections["width"], step.detections["height"]


def planner(model: HAPFI, tokenizer, engine: StepEngine) -> StreamingPlanner:
    return StreamingPlanner(model, tokenizer, HISTORY_LENGTH, engine=engine)


def compare_on_bags(model: HAPFI, tokenizer, engine: StepEngine, episodes: Sequence[SyntheticEpisode]) -> dict:
    """Every step of the bags with torch and the engine side by side: identical sub-goals, max logit diff."""
    reference, candidate = planner(model, tokenizer, TorchStep(model)), planner(model, tokenizer, engine)
    steps = same = 0
    largest = 0.0
    for episode in episodes:
        reference.reset(episode.instruction)
        candidate.reset(episode.instruction)
        for step in episode.steps:
            expected, got = reference.step(*frame_of(step)), candidate.step(*frame_of(step))
            steps += 1
            same += expected.subgoal == got.subgoal
            largest = max(largest, *(float(np.abs(expected.logits[name] - got.logits[name]).max()) for name in HEADS))
            reference.executed(step.expert)
            candidate.executed(step.expert)
    return {"steps": steps, "same_subgoal": same, "max_logit_diff": largest}


class Walk:
    """One planner cycling through the bags' steps, as on the robot (reset per episode, expert executed)."""

    def __init__(self, planner: StreamingPlanner, episodes: Sequence[SyntheticEpisode]):
        self.planner, self.steps = planner, [(episode, step) for episode in episodes for step in episode.steps]
        self.position = 0

    def timed_step(self) -> float:
        """Seconds of one ``planner.step`` (the next frame; reset and executed outside the clock)."""
        episode, step = self.steps[self.position % len(self.steps)]
        if step is episode.steps[0]:
            self.planner.reset(episode.instruction)
        started = time.perf_counter()
        self.planner.step(*frame_of(step))
        elapsed = time.perf_counter() - started
        self.planner.executed(step.expert)
        self.position += 1
        return elapsed


def timed_rounds(walks: dict[str, Walk], rounds: int, block: int) -> tuple[dict[str, list[float]], list[float]]:
    """Seconds of each step of every walk, ``block`` steps at a time, and of one 2048 matmul per round, after two
    warm-up rounds. Each block starts after ``common.SETTLE_S`` of sleep: a thread pool that spins after its work
    (libgomp's, ONNX Runtime's) would otherwise take the second core from the engine timed next."""
    a, b = torch.randn(PEAK_SIZE, PEAK_SIZE), torch.randn(PEAK_SIZE, PEAK_SIZE)
    durations: dict[str, list[float]] = {name: [] for name in walks}
    matmuls = []
    for round_number in range(rounds + 2):
        for name, walk in walks.items():
            time.sleep(SETTLE_S)
            elapsed = [walk.timed_step() for _ in range(block)]
            if round_number >= 2:
                durations[name].extend(elapsed)
        time.sleep(SETTLE_S)
        started = time.perf_counter()
        torch.mm(a, b)
        if round_number >= 2:
            matmuls.extend([time.perf_counter() - started] * block)
    return durations, matmuls


def mean_step_flops(model: HAPFI, tokenizer, episodes: Sequence[SyntheticEpisode]) -> float:
    """FLOPs of the torch step averaged over every step of the bags (text lengths vary)."""
    walk = Walk(planner(model, tokenizer, TorchStep(model)), episodes)
    with FlopCounterMode(display=False) as counter:
        for _ in walk.steps:
            walk.timed_step()
    return counter.get_total_flops() / len(walk.steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a few rounds: only check that the script works")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts (default 1 2)")
    parser.add_argument("--engines", nargs="+", default=["compile", "onnxruntime"],
                        choices=["compile", "onnxruntime"], help="engines beside torch eager")
    parser.add_argument("--block", type=int, default=10, help="steps per engine per round (default 10)")
    parser.add_argument("--checkpoint", default="hapfi-full", help="a folder or a shipped name (default hapfi-full)")
    arguments = parser.parse_args()
    checkpoint = find_shipped_model(arguments.checkpoint)
    model, tokenizer, _ = load_checkpoint(checkpoint)
    model.eval()
    episodes = bundled_episodes()
    flops = mean_step_flops(model, tokenizer, episodes)
    print(f"engines, {describe_machine(machine())}, GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT', 'unset')}; "
          f"{arguments.checkpoint}, l = {HISTORY_LENGTH}: {flops / 1e9:.3f} GFLOP/step (mean over the bags' steps)",
          flush=True)
    engines = list(arguments.engines)
    if "onnxruntime" in engines and missing_onnx_modules():
        print(f"  onnxruntime: skipped, {', '.join(missing_onnx_modules())} not importable "
              "(pip install -r requirements.txt to measure it)", flush=True)
        engines.remove("onnxruntime")
    rounds = 6 if arguments.quick else 60
    with tempfile.TemporaryDirectory() as folder:
        for threads in arguments.threads:
            torch.set_num_threads(threads)
            walks = {"torch": Walk(planner(model, tokenizer, TorchStep(model)), episodes)}
            for name in engines:
                started = time.perf_counter()
                engine = (CompiledStep(model) if name == "compile"
                          else onnxruntime_step(model, checkpoint, threads, Path(folder)))
                built = time.perf_counter() - started
                check = compare_on_bags(model, tokenizer, engine, episodes)
                print(f"  {threads} thread(s) {name}: built in {built:.1f} s; bags: {check['same_subgoal']}/"
                      f"{check['steps']} steps the same sub-goal, max |logit diff| {check['max_logit_diff']:.2e}",
                      flush=True)
                walks[name] = Walk(planner(model, tokenizer, engine), episodes)
            load_before = os.getloadavg()[0]
            durations, matmuls = timed_rounds(walks, rounds, arguments.block)
            gflops = [2 * PEAK_SIZE ** 3 / seconds / 1e9 for seconds in matmuls]
            print(f"  {threads} thread(s), {rounds} rounds, load {load_before:.2f} -> {os.getloadavg()[0]:.2f}: "
                  f"matmul p50 {statistics.median(gflops):.0f} GFLOP/s", flush=True)
            for name, seconds in durations.items():
                ratios = [step * rate * 1e9 / flops for step, rate in zip(seconds, gflops, strict=True)]
                p50, p90 = (float(np.percentile(seconds, q)) * 1e3 for q in (50, 90))
                print(f"    {name:12s} p50 {p50:7.2f} ms  p90 {p90:7.2f} ms  "
                      f"measured/ideal {statistics.median(ratios):5.2f}"
                      f"  ({statistics.median(durations['torch']) / statistics.median(seconds):.2f}x torch)",
                      flush=True)


if __name__ == "__main__":
    main()
