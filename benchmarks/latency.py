"""Issue 6 item 1: per-step planner latency, cached history (StreamingPlanner) against naive recomputation.

Cached: ``hapfi_ros.streaming.StreamingPlanner.step`` encodes only the current frame; the past l frames'
embeddings come from its buffer. Naive (a plain reading of the paper): every step re-encodes all l past
frames and the current one with ``HAPFI.encode_frames`` and averages the past ones. Both convert the
current camera frame and detections (``image_input``, ``box_mask``), trim the text padding and reuse the
episode's instruction encoding, so the difference is the history alone. Frames and detections come from
the bundled bags (300x300 rgb8); the models have random weights (``full`` row: RGB, boxes, visual and
sub-goal history).

    .venv/bin/python benchmarks/latency.py [--quick]

Writes the ``latency`` entry of benchmarks/results.json and benchmarks/latency_vs_history.png.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from common import (
    bundled_episodes,
    describe_machine,
    interleaved_durations,
    machine,
    percentiles_ms,
    random_model,
    results_path,
    save_result,
    standard_arguments,
)
from tokenizers import Tokenizer

from hapfi_ros.alfred.synth import SyntheticEpisode
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.inputs import box_mask, image_input
from hapfi_ros.model.tokenizer import encode_texts, trim_padding
from hapfi_ros.streaming import Prediction, StreamingPlanner
from hapfi_ros.subgoal import SubGoal, history_string

PLOT_NAME = "latency_vs_history.png"  # written beside the results JSON (benchmarks/ for a full run)
HISTORY_LENGTHS = {"small": (1, 4, 16, 64), "paper": (1, 4, 16)}
PRIOR_SUBGOALS = 6  # sub-goals already executed when the timed steps run (the same for every l)


class Frames:
    """The bundled bags' steps as an endless cycle of (rgb, detections, width, height)."""

    def __init__(self, episodes: Sequence[SyntheticEpisode]):
        self.items = [(step.image, step.detections["detections"], step.detections["width"],
                       step.detections["height"]) for episode in episodes for step in episode.steps]
        self.position = 0

    def next(self) -> tuple[np.ndarray, list[Mapping], int, int]:
        item = self.items[self.position % len(self.items)]
        self.position += 1
        return item


class NaivePlanner:
    """Streaming inference that keeps the past frames' input tensors and re-encodes all of them every step."""

    def __init__(self, model: HAPFI, tokenizer: Tokenizer, history_length: int):
        self.model, self.tokenizer = model, tokenizer
        self.past: deque[tuple[torch.Tensor, torch.Tensor]] = deque(maxlen=history_length)
        self.subgoals: list[SubGoal] = []
        self.instruction: tuple[torch.Tensor, torch.Tensor] | None = None

    def reset(self, instruction: str) -> None:
        ids, mask = map(torch.from_numpy, trim_padding(*encode_texts(self.tokenizer, [instruction],
                                                                     self.model.config.max_instruction_tokens)))
        with torch.inference_mode():
            self.instruction = (self.model.encode_instruction(ids, mask), mask)
        self.past.clear()
        self.subgoals.clear()

    def executed(self, subgoal: SubGoal) -> None:
        self.subgoals.append(subgoal)

    def inputs(self, rgb: np.ndarray, detections: Sequence[Mapping], width: int, height: int):
        size = self.model.config.image_size
        return torch.from_numpy(image_input(rgb, size)), torch.from_numpy(box_mask(detections, width, height, size))

    def step(self, rgb: np.ndarray, detections: Sequence[Mapping], width: int, height: int) -> Prediction:
        config = self.model.config
        current_inputs = self.inputs(rgb, detections, width, height)
        frames = [*self.past, current_inputs]
        instruction, instruction_mask = self.instruction
        with torch.inference_mode():
            embeddings = self.model.encode_frames(torch.stack([f[0] for f in frames]),
                                                  torch.stack([f[1] for f in frames]))
            current = embeddings[-1:]
            count = len(frames) - 1
            history = (embeddings[:-1].to(torch.float64).mean(0, keepdim=True).to(current.dtype) if count
                       else torch.zeros_like(current))
            subgoal_ids, subgoal_mask = map(torch.from_numpy, trim_padding(*encode_texts(
                self.tokenizer, [history_string(self.subgoals)], config.max_subgoal_tokens, keep="end")))
            logits = self.model(None, instruction_mask, subgoal_ids, subgoal_mask, current, history,
                                torch.tensor([count]), instruction_embedding=instruction)
        self.past.append(current_inputs)
        return Prediction.from_logits({name: value.numpy() for name, value in logits.items()})


def prepared_planners(model: HAPFI, tokenizer: Tokenizer, episode: SyntheticEpisode, history_length: int,
                      frames: Frames) -> tuple[StreamingPlanner, NaivePlanner]:
    """Both planners mid-episode: PRIOR_SUBGOALS executed and a full window of l past frames."""
    cached, naive = StreamingPlanner(model, tokenizer, history_length), NaivePlanner(model, tokenizer, history_length)
    prior = [step.expert for step in episode.steps][:PRIOR_SUBGOALS]
    prior += [prior[-1]] * (PRIOR_SUBGOALS - len(prior))
    for planner in (cached, naive):
        planner.reset(episode.instruction)
        for subgoal in prior:
            planner.executed(subgoal)
    rgb, detections, width, height = frames.next()
    past_inputs = naive.inputs(rgb, detections, width, height)
    with torch.inference_mode():
        embedding = model.encode_frames(past_inputs[0][None], past_inputs[1][None])[0]
    for _ in range(history_length):  # the window's content does not change the cost, its size does
        cached.buffer.add_frame(embedding.numpy())
        naive.past.append(past_inputs)
    return cached, naive


def agreement(model: HAPFI, tokenizer: Tokenizer, episode: SyntheticEpisode, history_length: int = 4) -> float:
    """Largest logit difference between the cached and naive paths over one episode from its start."""
    cached, naive = StreamingPlanner(model, tokenizer, history_length), NaivePlanner(model, tokenizer, history_length)
    worst = 0.0
    for planner in (cached, naive):
        planner.reset(episode.instruction)
    for step in episode.steps:
        inputs = (step.image, step.detections["detections"], step.detections["width"], step.detections["height"])
        first, second = cached.step(*inputs), naive.step(*inputs)
        worst = max(worst, *(float(np.abs(first.logits[h] - second.logits[h]).max()) for h in first.logits))
        cached.executed(step.expert)
        naive.executed(step.expert)
    return worst


def measure_preset(preset: str, quick: bool, episodes: list[SyntheticEpisode]) -> dict:
    model, tokenizer = random_model(preset, "full")
    frames = Frames(episodes)
    lengths = HISTORY_LENGTHS[preset][:1] if quick and preset == "paper" else HISTORY_LENGTHS[preset]
    if preset == "small":
        cached_repeats, naive_repeats, warmup = (5, 3, 1) if quick else (60, 20, 5)
    else:
        cached_repeats, naive_repeats, warmup = (1, 1, 1) if quick else (8, 3, 1)
    calls, repeats = {}, {}
    for length in lengths:
        cached, naive = prepared_planners(model, tokenizer, episodes[0], length, frames)
        calls[("cached", length)] = lambda planner=cached: planner.step(*frames.next())
        calls[("naive", length)] = lambda planner=naive: planner.step(*frames.next())
        repeats[("cached", length)], repeats[("naive", length)] = cached_repeats, naive_repeats
    for _ in range(warmup):  # the cached steps warm the kernels that the naive ones use
        for (method, _length), call in calls.items():
            if method == "cached":
                call()
    durations = interleaved_durations(calls, repeats, 0)
    rows = []
    for length in lengths:
        row = {"history_length": length, "cached": percentiles_ms(durations[("cached", length)]),
               "naive": percentiles_ms(durations[("naive", length)])}
        row["naive_over_cached_p50"] = round(row["naive"]["p50_ms"] / row["cached"]["p50_ms"], 2)
        print(f"  {preset:5s} l={length:3d}: cached p50 {row['cached']['p50_ms']:9.2f} ms p99 "
              f"{row['cached']['p99_ms']:9.2f} | naive p50 {row['naive']['p50_ms']:9.2f} ms p99 "
              f"{row['naive']['p99_ms']:9.2f} | naive/cached {row['naive_over_cached_p50']:.1f}x", flush=True)
        rows.append(row)
    by_length = {row["history_length"]: row for row in rows}
    result: dict = {"parameters_m": round(sum(p.numel() for p in model.parameters()) / 1e6, 2), "rows": rows}
    if 64 in by_length:
        result["cached_l64_over_l1"] = round(by_length[64]["cached"]["p50_ms"] / by_length[1]["cached"]["p50_ms"], 3)
        result["goal_flat_within_1.15x"] = result["cached_l64_over_l1"] <= 1.15
    if 16 in by_length:
        result["naive_over_cached_l16"] = by_length[16]["naive_over_cached_p50"]
        result["goal_10x_at_l16"] = by_length[16]["naive_over_cached_p50"] >= 10
    if preset == "small":
        result["max_logit_difference_cached_vs_naive"] = agreement(model, tokenizer, episodes[0])
    return result


def plot(results: dict[str, dict], path: Path, caption: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6.5, 4.2))
    colours = {"small": "tab:blue", "paper": "tab:red"}
    for preset, result in results.items():
        lengths = [row["history_length"] for row in result["rows"]]
        for method, style in (("cached", "-o"), ("naive", "--s")):
            p50 = [row[method]["p50_ms"] for row in result["rows"]]
            p99 = [row[method]["p99_ms"] for row in result["rows"]]
            axis.plot(lengths, p50, style, color=colours[preset], label=f"{preset} {method} (p50)")
            axis.fill_between(lengths, p50, p99, color=colours[preset], alpha=0.12)
    axis.set(xscale="log", yscale="log", xlabel="history length l (past frames averaged)",
             ylabel="per-step latency (ms)", title="HAPFI per-step latency, full row (shaded: p50..p99)")
    axis.set_xticks([1, 4, 16, 64], labels=["1", "4", "16", "64"])
    axis.grid(True, which="both", alpha=0.3)
    axis.legend(fontsize=8)
    figure.text(0.01, 0.005, caption, fontsize=6, color="grey")
    figure.tight_layout(rect=(0, 0.03, 1, 1))
    figure.savefig(path, dpi=110)
    plt.close(figure)


def run(quick: bool = False, out: Path | None = None) -> dict:
    out = results_path(quick, out)
    plot_path = out.parent / PLOT_NAME
    info = machine()
    print(f"latency (cached vs naive), {describe_machine(info)}", flush=True)
    episodes = bundled_episodes()
    presets = {preset: measure_preset(preset, quick, episodes) for preset in HISTORY_LENGTHS}
    plot(presets, plot_path, describe_machine(info) + (" (--quick)" if quick else ""))
    result = {"machine": info, "quick": quick, "row": "full", "prior_subgoals": PRIOR_SUBGOALS,
              "presets": presets, "plot": str(plot_path)}
    small = presets["small"]
    if "cached_l64_over_l1" in small:
        print(f"  small: cached l=64 / l=1 = {small['cached_l64_over_l1']:.3f} (goal <= 1.15); "
              f"naive/cached at l=16 = {small['naive_over_cached_l16']:.1f}x (goal >= 10)")
    if "naive_over_cached_l16" in presets["paper"]:
        print(f"  paper: naive/cached at l=16 = {presets['paper']['naive_over_cached_l16']:.1f}x (goal >= 10)")
    print(f"  cached and naive logits agree within {small['max_logit_difference_cached_vs_naive']:.2e}; "
          f"plot {plot_path}")
    save_result("latency", result, out)
    return result


if __name__ == "__main__":
    arguments = standard_arguments(__doc__.split("\n\n")[0]).parse_args()
    run(arguments.quick, arguments.out)
