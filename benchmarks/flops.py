"""Issue 6 item 2: FLOPs per planner step against the machine's measured dense matmul throughput.

FLOPs of one cached ``StreamingPlanner.step`` (full row, l = 4, mid-episode) are counted with
``torch.utils.flop_counter.FlopCounterMode`` (matmuls, convolutions, attention), split by encoder. The
machine's dense float32 throughput is measured in the same run (square ``torch.mm``, best of several),
so ideal time = FLOPs / throughput and efficiency = measured p50 / ideal.

The planner pads the instruction to ``max_instruction_tokens`` and the sub-goal history to
``max_subgoal_tokens`` at every step; the "trimmed" figures run the same step with the padding columns no
token needs removed (``hapfi_ros.training.dataset.trim_padding``, as training batches do), to show what
that reuse gives: same logits, fewer FLOPs.

    .venv/bin/python benchmarks/flops.py [--quick]
"""

from __future__ import annotations

import time
from pathlib import Path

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
    time_calls,
)
from latency import Frames
from torch.utils.flop_counter import FlopCounterMode

from hapfi_ros.history import Prediction, StreamingPlanner
from hapfi_ros.model.inputs import box_mask, image_tensor
from hapfi_ros.model.tokenizer import encode_texts
from hapfi_ros.subgoal import history_string
from hapfi_ros.training.dataset import trim_padding

HISTORY_LENGTH = 4
PRIOR_SUBGOALS = 6
AGREEMENT_STEPS = 4
MODULES = ("rgb", "boxes", "text", "fusion1", "grid", "text_stage2", "fusion2", "heads")


def matmul_gflops(size: int, repeats: int) -> float:
    """Dense float32 throughput of an n x n by n x n matmul: 2 n^3 / best time, in GFLOP/s."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    best = min(time_calls(lambda: torch.mm(a, b), repeats, warmup=2))
    return 2 * size ** 3 / best / 1e9


def shaped_matmul_gflops(rows: int, inner: int, columns: int, repeats: int) -> float:
    """Throughput of a matmul of a layer's shape (tokens x width by width x width'), in GFLOP/s."""
    a, b = torch.randn(rows, inner), torch.randn(inner, columns)
    best = min(time_calls(lambda: torch.mm(a, b), repeats, warmup=3))
    return 2 * rows * inner * columns / best / 1e9


class TrimmedTextPlanner:
    """A cached-history step whose instruction and sub-goal tokens are cut to what the texts need.

    Shares the StreamingPlanner's model, tokenizer and history buffer; only the text padding differs.
    """

    def __init__(self, planner: StreamingPlanner, instruction: str):
        self.planner = planner
        model = planner.model
        ids, mask = trim_padding(*encode_texts(planner.tokenizer, [instruction], model.config.max_instruction_tokens))
        with torch.inference_mode():
            self.instruction = (model.encode_instruction(ids, mask), mask)

    def step(self, rgb, detections, width, height) -> Prediction:
        planner, model = self.planner, self.planner.model
        config = model.config
        with torch.inference_mode():
            frame_rgb, frame_boxes = planner_input(planner, rgb, detections, width, height)
            current = model.encode_frames(frame_rgb[None], frame_boxes[None])
            ids, mask = trim_padding(*encode_texts(planner.tokenizer, [history_string(planner.buffer.subgoals)],
                                                   config.max_subgoal_tokens, keep="end"))
            mean, count = planner.buffer.frame_mean()
            history = torch.zeros_like(current) if mean is None else mean[None].to(current.dtype)
            logits, _ = model(None, self.instruction[1], ids, mask, current, history, torch.tensor([count]),
                              instruction_embedding=self.instruction[0])
        planner.buffer.add_frame(current[0])
        return Prediction.from_logits(logits)


def planner_input(planner: StreamingPlanner, rgb, detections, width, height):
    """(rgb (3, S, S), boxes (S, S)) of one frame, converted as the planner converts it."""
    size = planner.model.config.image_size
    return image_tensor(rgb, size), box_mask(detections, width, height, size, planner.score_threshold)


def trimmed_agreement(model, tokenizer, episode) -> float:
    """Largest logit difference, padded vs trimmed text, over an episode's first steps fed to two planners."""
    padded = StreamingPlanner(model, tokenizer, HISTORY_LENGTH)
    other = StreamingPlanner(model, tokenizer, HISTORY_LENGTH)
    padded.reset(episode.instruction)
    other.reset(episode.instruction)
    trimmed = TrimmedTextPlanner(other, episode.instruction)
    worst = 0.0
    for step in episode.steps[:AGREEMENT_STEPS]:
        inputs = (step.image, step.detections["detections"], step.detections["width"], step.detections["height"])
        first, second = padded.step(*inputs).logits, trimmed.step(*inputs).logits
        worst = max(worst, *(float((first[head] - second[head]).abs().max()) for head in first))
        padded.executed(step.expert)
        other.executed(step.expert)
    return worst


def counted(step, inputs) -> tuple[int, dict[str, int]]:
    """(total FLOPs of one call, FLOPs per top-level HAPFI module)."""
    with FlopCounterMode(display=False) as counter:
        step(*inputs)
    per_module = {}
    for name, counts in counter.get_flop_counts().items():
        parts = name.split(".")
        if len(parts) == 2 and parts[0] == "HAPFI" and parts[1] in MODULES:
            per_module[parts[1]] = int(sum(counts.values()))
        elif name in ("RGBEncoder", "BoxEncoder"):  # encode_frames calls the encoders directly
            per_module["rgb" if name == "RGBEncoder" else "boxes"] = int(sum(counts.values()))
    return int(counter.get_total_flops()), per_module


def measure_preset(preset: str, quick: bool, peak_gflops: float, frames: Frames, episode) -> dict:
    model, tokenizer = random_model(preset, "full")
    planner = StreamingPlanner(model, tokenizer, HISTORY_LENGTH)
    planner.reset(episode.instruction)
    for step in episode.steps[:PRIOR_SUBGOALS]:
        planner.executed(step.expert)
    for _ in range(HISTORY_LENGTH):
        planner.step(*frames.next())
    trimmed = TrimmedTextPlanner(planner, episode.instruction)
    difference = trimmed_agreement(model, tokenizer, episode)
    repeats = (3 if quick else 40) if preset == "small" else (1 if quick else 12)
    result = {"history_length": HISTORY_LENGTH, "prior_subgoals": PRIOR_SUBGOALS,
              "max_logit_difference_trimmed": difference}
    steps = {"padded": planner.step, "trimmed": trimmed.step}
    durations = interleaved_durations({name: lambda step=step: step(*frames.next()) for name, step in steps.items()},
                                      dict.fromkeys(steps, repeats), warmup=1)
    for name, step in steps.items():
        flops, per_module = counted(step, frames.next())
        timing = percentiles_ms(durations[name])
        ideal_ms = flops / (peak_gflops * 1e9) * 1e3
        result[name] = {"gflops_per_step": round(flops / 1e9, 4),
                        "gflops_by_module": {key: round(value / 1e9, 4) for key, value in per_module.items()},
                        "step": timing, "ideal_ms": round(ideal_ms, 3),
                        "measured_over_ideal": round(timing["p50_ms"] / ideal_ms, 2),
                        "achieved_gflops": round(flops / (timing["p50_ms"] / 1e3) / 1e9, 1)}
        print(f"  {preset:5s} {name:7s}: {flops / 1e9:8.3f} GFLOP/step, p50 {timing['p50_ms']:9.2f} ms, ideal "
              f"{ideal_ms:8.2f} ms, measured/ideal {result[name]['measured_over_ideal']:.2f} "
              f"({result[name]['achieved_gflops']:.1f} GFLOP/s)", flush=True)
    print(f"  {preset:5s} padded and trimmed logits agree within {difference:.2e}")
    if preset == "paper":
        result["goal_within_2x_of_ideal"] = result["padded"]["measured_over_ideal"] <= 2.0
    return result


def run(quick: bool = False, out: Path | None = None) -> dict:
    out = results_path(quick, out)
    info = machine()
    print(f"flops (efficiency against measured matmul throughput), {describe_machine(info)}", flush=True)
    started = time.perf_counter()
    matmul = {f"mm_{size}": round(matmul_gflops(size, 3 if quick else 10), 1) for size in (1024, 2048)}
    matmul["paper_mlp_197x768x3072"] = round(shaped_matmul_gflops(197, 768, 3072, 5 if quick else 30), 1)
    matmul["small_mlp_197x128x256"] = round(shaped_matmul_gflops(197, 128, 256, 20 if quick else 200), 1)
    peak = max(matmul["mm_1024"], matmul["mm_2048"])
    print(f"  dense float32 matmul: {matmul} GFLOP/s; peak used for ideal times {peak:.1f} GFLOP/s "
          f"({time.perf_counter() - started:.1f} s)", flush=True)
    episode = bundled_episodes()[0]
    frames = Frames(bundled_episodes())
    presets = {preset: measure_preset(preset, quick, peak, frames, episode) for preset in ("small", "paper")}
    result = {"machine": info, "quick": quick, "row": "full", "matmul_gflops": matmul, "peak_gflops": peak,
              "presets": presets}
    save_result("flops", result, out)
    return result


if __name__ == "__main__":
    arguments = standard_arguments(__doc__.split("\n\n")[0]).parse_args()
    run(arguments.quick, arguments.out)
