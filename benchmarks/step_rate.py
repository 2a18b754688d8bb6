"""Issue 29 item 4: the shipped full row's planner step (``StreamingPlanner.step``, l = 4, the bundled bags' frames
in turn, the expert's sub-goal executed after each) on 1 and 2 torch threads, and its ratio to the FLOP ideal:
FLOPs by ``torch.utils.flop_counter``, a 2048 float32 matmul timed round-robin with the steps (as ``flops.py``).
Runs under any checkout's PYTHONPATH, so that two code versions alternate:

    PYTHONPATH=/tmp/hapfi-before .venv/bin/python benchmarks/step_rate.py
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from common import bundled_episodes
from latency import Frames
from torch.utils.flop_counter import FlopCounterMode

from hapfi_ros.model.checkpoint import load_checkpoint
from hapfi_ros.paths import find_shipped_model
from hapfi_ros.streaming import StreamingPlanner

MATMUL = 2048


def measure(threads: tuple[int, ...], rounds: int) -> dict:
    model, tokenizer, _ = load_checkpoint(find_shipped_model("hapfi-full"))
    episodes = bundled_episodes()
    frames = Frames(episodes)
    experts = [step.expert for episode in episodes for step in episode.steps]
    planner = StreamingPlanner(model, tokenizer, 4)
    planner.reset(episodes[0].instruction)

    def step(number: int) -> None:
        planner.step(*frames.next())
        planner.executed(experts[number % len(experts)])

    for number in range(6):
        step(number)
    with FlopCounterMode(display=False) as counter:
        step(6)
    flops = counter.get_total_flops()
    a, b = torch.randn(MATMUL, MATMUL), torch.randn(MATMUL, MATMUL)
    result = {"gflop_per_step": round(flops / 1e9, 4)}
    for count in threads:
        torch.set_num_threads(count)
        steps, ratios = [], []
        for number in range(3):
            step(number)
            torch.mm(a, b)
        for number in range(rounds):
            started = time.perf_counter()
            step(number)
            steps.append(time.perf_counter() - started)
            started = time.perf_counter()
            torch.mm(a, b)
            ratios.append(steps[-1] / (flops / (2 * MATMUL ** 3 / (time.perf_counter() - started))))
        result[f"threads_{count}"] = {"p50_ms": round(statistics.median(steps) * 1e3, 2),
                                      "ratio_to_ideal": round(statistics.median(ratios), 2)}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts (default 1 2)")
    parser.add_argument("--rounds", type=int, default=40, help="timed steps per thread count (default 40)")
    arguments = parser.parse_args()
    print(json.dumps(measure(tuple(arguments.threads), arguments.rounds)))


if __name__ == "__main__":
    main()
