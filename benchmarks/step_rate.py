"""Issue 29 item 4: the shipped full row's planner step (``StreamingPlanner.step``, l = 4, the bundled bags' frames
in turn, the expert's sub-goal executed after each) on 1 and 2 torch threads, and its ratio to the FLOP ideal:
FLOPs by ``torch.utils.flop_counter``, a 2048 float32 matmul timed round-robin with the steps (as ``flops.py``).
Runs under any checkout's PYTHONPATH, so that two code versions alternate:

    PYTHONPATH=/tmp/hapfi-before .venv/bin/python benchmarks/step_rate.py
    .venv/bin/python benchmarks/step_rate.py --engine onnxruntime --checkpoint DIR   # DIR exported by hapfi export

Each step and each matmul starts after ``common.SETTLE_S`` of sleep, so that a thread pool spinning after its work
(libgomp's after the matmul, ONNX Runtime's after a step) does not take the second core from the next one.
The FLOPs are the torch step's (FlopCounterMode cannot see into ONNX Runtime; both run the same graph).
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import time

import torch
from common import SETTLE_S, bundled_episodes, top_ops
from torch.utils.flop_counter import FlopCounterMode

from hapfi_ros.model.checkpoint import load_checkpoint
from hapfi_ros.paths import find_shipped_model
from hapfi_ros.streaming import StreamingPlanner

MATMUL = 2048


def measure(threads: tuple[int, ...], rounds: int, engine: str = "torch", checkpoint: str = "hapfi-full",
            profile: int = 0) -> dict:
    folder = find_shipped_model(checkpoint)
    model, tokenizer, _ = load_checkpoint(folder)
    episodes = bundled_episodes()
    bag_steps = [step for episode in episodes for step in episode.steps]  # latency.Frames, which older code lacks
    position = itertools.count()

    def step(planner: StreamingPlanner, number: int) -> None:
        frame = bag_steps[next(position) % len(bag_steps)]
        planner.step(frame.image, frame.detections["detections"], frame.detections["width"],
                     frame.detections["height"])
        planner.executed(bag_steps[number % len(bag_steps)].expert)

    counted = StreamingPlanner(model, tokenizer, 4)
    counted.reset(episodes[0].instruction)
    for number in range(6):
        step(counted, number)
    with FlopCounterMode(display=False) as counter:
        step(counted, 6)
    flops = counter.get_total_flops()
    a, b = torch.randn(MATMUL, MATMUL), torch.randn(MATMUL, MATMUL)
    result = {"engine": engine, "gflop_per_step": round(flops / 1e9, 4)}
    for count in threads:
        torch.set_num_threads(count)
        planner = (counted if engine == "torch" else
                   StreamingPlanner.from_checkpoint(folder, engine, threads=count, history_length=4))
        planner.reset(episodes[0].instruction)
        steps, ratios = [], []
        for number in range(3):
            step(planner, number)
            torch.mm(a, b)
        for number in range(rounds):
            time.sleep(SETTLE_S)
            started = time.perf_counter()
            step(planner, number)
            steps.append(time.perf_counter() - started)
            time.sleep(SETTLE_S)
            started = time.perf_counter()
            torch.mm(a, b)
            ratios.append(steps[-1] / (flops / (2 * MATMUL ** 3 / (time.perf_counter() - started))))
        result[f"threads_{count}"] = {"p50_ms": round(statistics.median(steps) * 1e3, 2),
                                      "ratio_to_ideal": round(statistics.median(ratios), 2)}
        if profile and engine == "torch":  # 20 more steps under the profiler (not in the figures above)
            result[f"threads_{count}"]["profile"] = top_ops(
                lambda planner=planner: [step(planner, number) for number in range(20)], profile)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts (default 1 2)")
    parser.add_argument("--rounds", type=int, default=40, help="timed steps per thread count (default 40)")
    parser.add_argument("--engine", default="torch", choices=["torch", "onnxruntime"],
                        help="the planner's engine (default torch; onnxruntime needs the checkpoint exported)")
    parser.add_argument("--checkpoint", default="hapfi-full", help="a folder or a shipped name (default hapfi-full)")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="torch engine: also step 20 times under torch.profiler and give its N ops with the "
                             "most self time (default 0: none)")
    arguments = parser.parse_args()
    print(json.dumps(measure(tuple(arguments.threads), arguments.rounds, arguments.engine, arguments.checkpoint,
                             arguments.profile)))


if __name__ == "__main__":
    main()
