"""Issue 29 item 4: the small planner step on other engines, against torch eager and the FLOP ideal.

The shipped full row (``models/hapfi-full``, l = 4) steps the bundled bags with ``StreamingPlanner.step``
(torch eager) and with ``EnginePlanner``, which runs the same step but hands one graph -- the current
frame's encoders, the sub-goal text, both fusion blocks, the grid ViT and the heads -- to an engine:

- ``torch.compile``: inductor with weight freezing, text lengths dynamic;
- ``onnxruntime``: the graph exported with ``torch.onnx.export(dynamo=True)``, text lengths dynamic, run by
  ONNX Runtime's CPU provider (only when onnx, onnxscript and onnxruntime are importable; said otherwise).

Tokenising, the input tensors and the history buffer stay in Python as in ``step_together``. For each torch
thread count: every engine walks every step of the bags beside torch eager (teacher-forced history: the
expert's sub-goal executed after each step) and the predicted sub-goals and logits are compared; then the
engines and a square 2048 matmul are timed round-robin, as ``benchmarks/flops.py`` does, and measured / ideal
is the median over the rounds of step time x that round's matmul GFLOP/s / the step's FLOPs.

    .venv/bin/python benchmarks/engines.py [--quick] [--threads 1 2] [--engines torch compile onnxruntime]

Prints its figures and writes nothing (a candidate's study, not part of ``make bench``).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as functional
from common import bundled_episodes, describe_machine, machine
from torch import Tensor, nn
from torch.utils.flop_counter import FlopCounterMode

from hapfi_ros.alfred.synth import SyntheticEpisode
from hapfi_ros.model.checkpoint import load_checkpoint
from hapfi_ros.model.encoders import embedded_patch_tokens
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.heads import HEADS
from hapfi_ros.model.tokenizer import encode_texts, trim_padding
from hapfi_ros.paths import find_shipped_model
from hapfi_ros.streaming import Prediction, StreamingPlanner
from hapfi_ros.subgoal import history_string

HISTORY_LENGTH = 4
PEAK_SIZE = 2048
INPUT_NAMES = ("rgb", "boxes", "instruction", "instruction_mask", "subgoal_ids", "subgoal_mask", "history",
               "history_count")
OUTPUT_NAMES = (*HEADS, "current")
Graph = Callable[..., Sequence[Tensor]]


class StepGraph(nn.Module):
    """One step as a pure function: current frame, cached instruction, S_<n ids and history mean -> the three
    heads' logits and the current frame's embedding. The box patches sum the encoder's table (a buffer here)
    over each patch's pixels as ``BoxEncoder.embed_patches`` does, by a gather and a sum (the ONNX exporter
    turns ``embedding_bag`` into a loop over the 196 patches)."""

    def __init__(self, model: HAPFI):
        super().__init__()
        self.model = model
        with torch.inference_mode():
            table = model.boxes.patch_table().clone()                              # (Q, C, Dv)
        positions, classes, width = table.shape
        self.register_buffer("box_table", table.reshape(positions * classes, width).clone(), persistent=False)
        self.register_buffer("box_offsets", torch.arange(positions) * classes, persistent=False)

    def embed_boxes(self, boxes: Tensor) -> Tensor:
        # boxes (1, S, S) int64 -> (1, P, Dv), BoxEncoder.embed_patches's sum
        vit = self.model.boxes.vit
        size, patch = vit.config.image_size, vit.config.patch_size
        cells = size // patch
        classes = (boxes.view(boxes.shape[0], cells, patch, cells, patch).transpose(2, 3)
                   .reshape(boxes.shape[0] * cells * cells, patch * patch))
        patches = functional.embedding(classes + self.box_offsets, self.box_table).sum(1)
        patches = patches + vit.embeddings.patch_embeddings.projection.bias
        return embedded_patch_tokens(vit, patches.view(boxes.shape[0], cells * cells, -1))

    def forward(self, rgb: Tensor, boxes: Tensor, instruction: Tensor, instruction_mask: Tensor,
                subgoal_ids: Tensor, subgoal_mask: Tensor, history: Tensor,
                history_count: Tensor) -> tuple[Tensor, ...]:
        current = self.model.rgb(rgb) + self.embed_boxes(boxes)
        logits = self.model(None, instruction_mask, subgoal_ids, subgoal_mask, current, history, history_count,
                            instruction_embedding=instruction)
        return (*(logits[name] for name in HEADS), current)


class EnginePlanner(StreamingPlanner):
    """``StreamingPlanner`` whose step runs ``graph`` (a StepGraph on some engine); batch of one episode."""

    def __init__(self, model: HAPFI, tokenizer, graph: Graph, history_length: int | None = None):
        super().__init__(model, tokenizer, history_length)
        self.graph = graph

    def step(self, rgb=None, detections=None, width=None, height=None) -> Prediction:
        config = self.model.config
        with torch.inference_mode():
            rgb_input, boxes = self._frame_inputs(rgb, detections, width, height)
            text = history_string(self.buffer.subgoals[-(config.max_subgoal_tokens - 2):], config.subgoal_words)
            ids, mask = trim_padding(*encode_texts(self.tokenizer, [text], config.max_subgoal_tokens, keep="end"))
            mean, count = self.buffer.frame_mean()
            history = (torch.zeros(1, config.num_patches, config.vision_width) if mean is None
                       else mean[None].float())
            instruction, instruction_mask = self._instruction
            *logits, current = self.graph(rgb_input, boxes, instruction, instruction_mask, ids, mask, history,
                                          torch.tensor([count]))
        prediction = Prediction.from_logits(dict(zip(HEADS, logits, strict=True)), 0, self.refused)
        self.buffer.add_frame(current[0])
        self._steps += 1
        return prediction


def frame_of(step) -> tuple:
    return step.image, step.detections["detections"], step.detections["width"], step.detections["height"]


def example_inputs(graph: StepGraph, tokenizer, episode: SyntheticEpisode) -> tuple[Tensor, ...]:
    """The StepGraph inputs of the episode's fifth step (history and S_<n not empty), for tracing."""
    captured: list[tuple[Tensor, ...]] = []

    def eager(*inputs: Tensor) -> Sequence[Tensor]:
        captured.append(inputs)
        return graph(*inputs)

    probe = EnginePlanner(graph.model, tokenizer, eager, HISTORY_LENGTH)
    probe.reset(episode.instruction)
    for step in episode.steps[:HISTORY_LENGTH + 1]:
        probe.step(*frame_of(step))
        probe.executed(step.expert)
    return captured[-1]


def inductor_graph(graph: StepGraph, example: tuple[Tensor, ...]) -> Graph:
    """StepGraph compiled by inductor with frozen weights; the text lengths marked dynamic."""
    import torch._inductor.config as inductor_config

    inductor_config.freezing = True
    compiled = torch.compile(graph, dynamic=None)
    config = graph.model.config
    longest = {2: config.max_instruction_tokens, 3: config.max_instruction_tokens, 4: config.max_subgoal_tokens,
               5: config.max_subgoal_tokens}   # input index -> its text length's bound ([CLS] and [SEP]: >= 2)

    def run(*inputs: Tensor) -> Sequence[Tensor]:
        for index, bound in longest.items():
            torch._dynamo.mark_dynamic(inputs[index], 1, min=2, max=bound)
        return compiled(*inputs)

    with torch.inference_mode():
        run(*example)
    return run


def onnxruntime_graph(graph: StepGraph, example: tuple[Tensor, ...], threads: int, folder: Path) -> Graph:
    """StepGraph exported to ONNX (dynamic text lengths) and run by an ONNX Runtime CPU session."""
    import onnxruntime

    path = folder / "hapfi_step.onnx"
    if not path.exists():
        config = graph.model.config
        instruction = torch.export.Dim("instruction", min=1, max=config.max_instruction_tokens)
        subgoals = torch.export.Dim("subgoals", min=1, max=config.max_subgoal_tokens)
        shapes = ({}, {}, {1: instruction}, {1: instruction}, {1: subgoals}, {1: subgoals}, {}, {})
        torch.onnx.export(graph, example, str(path), dynamo=True, dynamic_shapes=shapes,
                          input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES), optimize=True,
                          verbose=False)
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    options.log_severity_level = 3
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def run(*inputs: Tensor) -> Sequence[Tensor]:
        outputs = session.run(None, {name: value.numpy() for name, value in zip(INPUT_NAMES, inputs, strict=True)})
        return [torch.from_numpy(output) for output in outputs]

    return run


def missing_onnx_modules() -> list[str]:
    return [name for name in ("onnx", "onnxscript", "onnxruntime") if importlib.util.find_spec(name) is None]


def compare_on_bags(model: HAPFI, tokenizer, graph: Graph, episodes: Sequence[SyntheticEpisode]) -> dict:
    """Every step of the bags with torch eager and the engine side by side: identical sub-goals, max logit diff."""
    eager = StreamingPlanner(model, tokenizer, HISTORY_LENGTH)
    engine = EnginePlanner(model, tokenizer, graph, HISTORY_LENGTH)
    steps = same = 0
    largest = 0.0
    for episode in episodes:
        eager.reset(episode.instruction)
        engine.reset(episode.instruction)
        for step in episode.steps:
            expected, got = eager.step(*frame_of(step)), engine.step(*frame_of(step))
            steps += 1
            same += expected.subgoal == got.subgoal
            largest = max(largest, *(float((expected.logits[name] - got.logits[name]).abs().max()) for name in HEADS))
            eager.executed(step.expert)
            engine.executed(step.expert)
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


def timed_rounds(walks: dict[str, Walk], rounds: int) -> tuple[dict[str, list[float]], list[float]]:
    """Seconds of one step of every walk and of one 2048 matmul per round, after two warm-up rounds."""
    a, b = torch.randn(PEAK_SIZE, PEAK_SIZE), torch.randn(PEAK_SIZE, PEAK_SIZE)
    durations: dict[str, list[float]] = {name: [] for name in walks}
    matmuls = []
    for round_number in range(rounds + 2):
        for name, walk in walks.items():
            elapsed = walk.timed_step()
            if round_number >= 2:
                durations[name].append(elapsed)
        started = time.perf_counter()
        torch.mm(a, b)
        if round_number >= 2:
            matmuls.append(time.perf_counter() - started)
    return durations, matmuls


def mean_step_flops(model: HAPFI, tokenizer, episodes: Sequence[SyntheticEpisode]) -> float:
    """FLOPs of ``StreamingPlanner.step`` averaged over every step of the bags (text lengths vary)."""
    walk = Walk(StreamingPlanner(model, tokenizer, HISTORY_LENGTH), episodes)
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
    parser.add_argument("--checkpoint", default="hapfi-full", help="a folder or a shipped name (default hapfi-full)")
    arguments = parser.parse_args()
    model, tokenizer, _ = load_checkpoint(find_shipped_model(arguments.checkpoint))
    model.eval()
    episodes = bundled_episodes()
    flops = mean_step_flops(model, tokenizer, episodes)
    print(f"engines, {describe_machine(machine())}, GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT', 'unset')}; "
          f"{arguments.checkpoint}, l = {HISTORY_LENGTH}: {flops / 1e9:.3f} GFLOP/step (mean over the bags' steps)",
          flush=True)
    engines = list(arguments.engines)
    if "onnxruntime" in engines and missing_onnx_modules():
        print(f"  onnxruntime: skipped, {', '.join(missing_onnx_modules())} not importable "
              "(pip install onnx onnxscript onnxruntime to measure it)", flush=True)
        engines.remove("onnxruntime")
    step_graph = StepGraph(model).eval()
    example = example_inputs(step_graph, tokenizer, episodes[0])
    rounds = 6 if arguments.quick else 60
    with tempfile.TemporaryDirectory() as folder:
        for threads in arguments.threads:
            torch.set_num_threads(threads)
            walks = {"torch": Walk(StreamingPlanner(model, tokenizer, HISTORY_LENGTH), episodes)}
            for name in engines:
                started = time.perf_counter()
                graph = (inductor_graph(step_graph, example) if name == "compile"
                         else onnxruntime_graph(step_graph, example, threads, Path(folder)))
                built = time.perf_counter() - started
                check = compare_on_bags(model, tokenizer, graph, episodes)
                print(f"  {threads} thread(s) {name}: built in {built:.1f} s; bags: {check['same_subgoal']}/"
                      f"{check['steps']} steps the same sub-goal, max |logit diff| {check['max_logit_diff']:.2e}",
                      flush=True)
                walks[name] = Walk(EnginePlanner(model, tokenizer, graph, HISTORY_LENGTH), episodes)
            load_before = os.getloadavg()[0]
            durations, matmuls = timed_rounds(walks, rounds)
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
