"""Issue 6 item 2: FLOPs per planner step against the machine's measured dense matmul throughput.

FLOPs of one cached ``StreamingPlanner.step`` (full row, l = 4, mid-episode) are counted with
``torch.utils.flop_counter.FlopCounterMode`` (matmuls, convolutions, attention), split by encoder.
The machine's dense float32 throughput is a square 2048 ``torch.mm`` timed round-robin with the steps
(one matmul, one step per round), so a minute in which this machine runs slow slows both alike: each
round gives ideal time = FLOPs / that round's matmul throughput, and measured / ideal is the median over
the rounds. The same against the best matmul of the run is printed too (the strictest ideal).

    .venv/bin/python benchmarks/flops.py [--quick]
"""

from __future__ import annotations

import statistics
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

from hapfi_ros.streaming import StreamingPlanner

HISTORY_LENGTH = 4
PRIOR_SUBGOALS = 6
PEAK_SIZE = 2048  # the square matmul timed beside the steps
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


def measure_preset(preset: str, quick: bool, frames: Frames, episode) -> dict:
    model, tokenizer = random_model(preset, "full")
    planner = StreamingPlanner(model, tokenizer, HISTORY_LENGTH)
    planner.reset(episode.instruction)
    for step in episode.steps[:PRIOR_SUBGOALS]:
        planner.executed(step.expert)
    for _ in range(HISTORY_LENGTH):
        planner.step(*frames.next())
    flops, per_module = counted(planner.step, frames.next())
    a, b = torch.randn(PEAK_SIZE, PEAK_SIZE), torch.randn(PEAK_SIZE, PEAK_SIZE)
    repeats = (3 if quick else 40) if preset == "small" else (1 if quick else 12)
    durations = interleaved_durations({"step": lambda: planner.step(*frames.next()), "matmul": lambda: torch.mm(a, b)},
                                      {"step": repeats, "matmul": repeats}, warmup=1)
    matmul_gflops_rounds = [2 * PEAK_SIZE ** 3 / seconds / 1e9 for seconds in durations["matmul"]]
    # per round: step time / ideal time, ideal = FLOPs / that round's matmul throughput
    ratios = [step * gflops * 1e9 / flops for step, gflops in zip(durations["step"], matmul_gflops_rounds, strict=True)]
    timing = percentiles_ms(durations["step"])
    best_gflops = max(matmul_gflops_rounds)
    result = {"history_length": HISTORY_LENGTH, "prior_subgoals": PRIOR_SUBGOALS,
              "gflops_per_step": round(flops / 1e9, 4),
              "gflops_by_module": {key: round(value / 1e9, 4) for key, value in per_module.items()},
              "step": timing, "achieved_gflops": round(flops / (timing["p50_ms"] / 1e3) / 1e9, 1),
              "matmul_gflops_p50": round(statistics.median(matmul_gflops_rounds), 1),
              "matmul_gflops_best": round(best_gflops, 1),
              "ideal_ms_at_p50_matmul": round(flops / statistics.median(matmul_gflops_rounds) / 1e6, 3),
              "measured_over_ideal": round(statistics.median(ratios), 2),
              "measured_over_ideal_at_best_matmul": round(timing["p50_ms"] / (flops / best_gflops / 1e6), 2)}
    print(f"  {preset:5s}: {flops / 1e9:8.3f} GFLOP/step, p50 {timing['p50_ms']:9.2f} ms "
          f"({result['achieved_gflops']:.1f} GFLOP/s); matmul beside it p50 {result['matmul_gflops_p50']:.1f}, "
          f"best {best_gflops:.1f} GFLOP/s; measured/ideal {result['measured_over_ideal']:.2f} (median of "
          f"{repeats} rounds), {result['measured_over_ideal_at_best_matmul']:.2f} at the best matmul", flush=True)
    if preset == "paper":
        result["goal_within_2x_of_ideal"] = result["measured_over_ideal"] <= 2.0
    return result


def run(quick: bool = False, out: Path | None = None) -> dict:
    out = results_path(quick, out)
    info = machine()
    print(f"flops (efficiency against measured matmul throughput), {describe_machine(info)}", flush=True)
    started = time.perf_counter()
    matmul = {f"mm_{size}": round(matmul_gflops(size, 3 if quick else 10), 1) for size in (1024, 2048)}
    matmul["paper_mlp_197x768x3072"] = round(shaped_matmul_gflops(197, 768, 3072, 5 if quick else 30), 1)
    matmul["small_mlp_197x128x256"] = round(shaped_matmul_gflops(197, 128, 256, 20 if quick else 200), 1)
    print(f"  dense float32 matmul, best of each: {matmul} GFLOP/s ({time.perf_counter() - started:.1f} s)",
          flush=True)
    episode = bundled_episodes()[0]
    frames = Frames(bundled_episodes())
    presets = {preset: measure_preset(preset, quick, frames, episode) for preset in ("small", "paper")}
    result = {"machine": info, "quick": quick, "row": "full", "matmul_gflops": matmul,
              "presets": presets}
    save_result("flops", result, out)
    return result


if __name__ == "__main__":
    arguments = standard_arguments(__doc__.split("\n\n")[0]).parse_args()
    run(arguments.quick, arguments.out)
