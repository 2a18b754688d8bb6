"""The planner's ``threads`` parameter: per-step latency on 1 and 2 torch threads, quiet and beside a busy process.

``StreamingPlanner.step`` of a random ``small`` full-row model (the shipped checkpoints' preset) on the
bundled bags' frames, with torch on 1 and on 2 CPU threads, timed round-robin; then again while another
process spins on one core (``while True: pass``), as a detector or a second node would on a robot's small
computer. The timing runs in a child process with the nodes' GOMP_SPINCOUNT
(``hapfi_ros.nodes.NODES_GOMP_SPINCOUNT``), which libgomp reads once, when torch loads.

    .venv/bin/python benchmarks/threads.py [--quick]

Writes the ``threads`` entry of benchmarks/results.json.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import torch
from common import (
    bundled_episodes,
    describe_machine,
    machine,
    percentiles_ms,
    random_model,
    results_path,
    save_result,
    standard_arguments,
)
from latency import Frames

from hapfi_ros.nodes import NODES_GOMP_SPINCOUNT
from hapfi_ros.streaming import StreamingPlanner

THREADS = (1, 2)
#: Steps per episode before the planner is reset (the history of a typical plan).
EPISODE_STEPS = 12


@contextmanager
def busy_core():
    """Another process spinning on one core while the block runs."""
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield
    finally:
        spinner.kill()
        spinner.wait()


def step_durations(planner: StreamingPlanner, frames: Frames, instruction: str,
                   repeats: int) -> dict[int, list[float]]:
    """Per-step seconds for every thread count, one step of each per round."""
    durations: dict[int, list[float]] = {threads: [] for threads in THREADS}
    for round_number in range(repeats + 2):  # two warm-up rounds
        for threads in THREADS:
            torch.set_num_threads(threads)
            if planner.steps >= EPISODE_STEPS:
                planner.reset(instruction)
            started = time.perf_counter()
            planner.step(*frames.next())
            if round_number >= 2:
                durations[threads].append(time.perf_counter() - started)
    return durations


def measure(quick: bool) -> list[dict]:
    """The rows (load, threads, percentiles), measured in this process (torch loaded with its GOMP_SPINCOUNT)."""
    episodes = bundled_episodes()
    model, tokenizer = random_model("small", "full")
    planner = StreamingPlanner(model, tokenizer)
    planner.reset(episodes[0].instruction)
    frames = Frames(episodes)
    repeats = 5 if quick else 60
    rows = []
    for load in ("quiet", "one core busy"):
        if load == "quiet":
            durations = step_durations(planner, frames, episodes[0].instruction, repeats)
        else:
            with busy_core():
                durations = step_durations(planner, frames, episodes[0].instruction, repeats)
        rows += [{"load": load, "threads": threads, **percentiles_ms(durations[threads])} for threads in THREADS]
    torch.set_num_threads(max(THREADS))
    return rows


def run(quick: bool = False, out: Path | None = None) -> dict:
    out = results_path(quick, out)
    info = machine()
    print(f"threads (planner step on 1 and 2 torch threads, quiet and beside a busy process), "
          f"{describe_machine(info)}", flush=True)
    env = dict(os.environ, GOMP_SPINCOUNT=NODES_GOMP_SPINCOUNT)
    child = subprocess.run([sys.executable, __file__, "--worker", *(["--quick"] if quick else [])], env=env,
                           cwd=Path(__file__).parent, capture_output=True, text=True, check=False)
    if child.returncode != 0:
        raise SystemExit(f"threads worker failed ({child.returncode}):\n{child.stderr[-2000:]}")
    rows = json.loads(child.stdout.strip().splitlines()[-1])
    for row in rows:
        print(f"  {row['load']:13s} {row['threads']} thread{'s' if row['threads'] > 1 else ' '}: "
              f"p50 {row['p50_ms']:8.2f} ms, p99 {row['p99_ms']:8.2f} ms", flush=True)
    by_key = {(row["load"], row["threads"]): row["p50_ms"] for row in rows}
    result = {"machine": info, "quick": quick, "row": "full", "preset": "small", "gomp_spincount": NODES_GOMP_SPINCOUNT,
              "rows": rows,
              "quiet_two_over_one_p50": round(by_key[("quiet", 2)] / by_key[("quiet", 1)], 2),
              "busy_two_over_one_p50": round(by_key[("one core busy", 2)] / by_key[("one core busy", 1)], 2)}
    print(f"  2 threads / 1 thread at p50: quiet {result['quiet_two_over_one_p50']:.2f}x, one core busy "
          f"{result['busy_two_over_one_p50']:.2f}x", flush=True)
    save_result("threads", result, out)
    return result


if __name__ == "__main__":
    parser = standard_arguments(__doc__.split("\n\n")[0])
    parser.add_argument("--worker", action="store_true", help="measure here and print the rows as JSON (internal)")
    arguments = parser.parse_args()
    if arguments.worker:
        print(json.dumps(measure(arguments.quick)))
    else:
        run(arguments.quick, arguments.out)
