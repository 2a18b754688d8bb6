"""The planner's ``threads`` parameter: per-step latency on 1 and 2 torch threads, quiet and beside a busy process.

``StreamingPlanner.step`` of a random ``small`` full-row model (the shipped checkpoints' preset) on the
bundled bags' frames, with torch on 1 and on 2 CPU threads, timed round-robin; then again while another
process spins on one core (``while True: pass``), as a detector or a second node would on a robot's small
computer. Each thread count has its own planner walking the same episodes (reset at
each start, the expert's sub-goal executed after each step). The timing runs in a child process with the
nodes' GOMP_SPINCOUNT (``hapfi_ros.nodes``; yours where you set it), which libgomp reads once, when torch
loads.

    .venv/bin/python benchmarks/threads.py [--quick]

Writes the ``threads`` entry of benchmarks/results.json.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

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

import hapfi_ros.nodes  # noqa: F401  (sets GOMP_SPINCOUNT as the nodes do, unless it is set)
from hapfi_ros.alfred.synth import SyntheticEpisode
from hapfi_ros.streaming import StreamingPlanner

THREADS = (1, 2)


class EpisodeWalk:
    """One planner walking the bundled episodes in turn, as on the robot: reset at each episode's start, the
    expert's sub-goal reported executed after each step."""

    def __init__(self, planner: StreamingPlanner, episodes: Sequence[SyntheticEpisode]) -> None:
        self.planner, self.episodes = planner, episodes
        self.episode, self.step = 0, 0

    def timed_step(self) -> float:
        """Seconds of one ``StreamingPlanner.step`` (the episode's next frame and detections)."""
        episode = self.episodes[self.episode]
        if self.step == 0:
            self.planner.reset(episode.instruction)
        step = episode.steps[self.step]
        inputs = (step.image, step.detections["detections"], step.detections["width"], step.detections["height"])
        started = time.perf_counter()
        self.planner.step(*inputs)
        elapsed = time.perf_counter() - started
        self.planner.executed(step.expert)
        self.step += 1
        if self.step == len(episode.steps):
            self.episode, self.step = (self.episode + 1) % len(self.episodes), 0
        return elapsed


@contextmanager
def busy_core() -> Iterator[None]:
    """Another process spinning on one core while the block runs."""
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield
    finally:
        spinner.kill()
        spinner.wait()


def step_durations(walks: dict[int, EpisodeWalk], repeats: int) -> dict[int, list[float]]:
    """Per-step seconds for every thread count (each with its own planner on the same steps), one step of each
    per round, after two warm-up rounds."""
    durations: dict[int, list[float]] = {threads: [] for threads in walks}
    for round_number in range(repeats + 2):
        for threads, walk in walks.items():
            torch.set_num_threads(threads)
            elapsed = walk.timed_step()
            if round_number >= 2:
                durations[threads].append(elapsed)
    return durations


def measure(quick: bool) -> list[dict[str, Any]]:
    """The rows (load, threads, percentiles), measured in this process (torch loaded with its GOMP_SPINCOUNT)."""
    episodes = bundled_episodes()
    model, tokenizer = random_model("small", "full")
    walks = {threads: EpisodeWalk(StreamingPlanner(model, tokenizer), episodes) for threads in THREADS}
    repeats = 5 if quick else 60
    default_threads = torch.get_num_threads()
    rows = []
    try:
        for load, beside in (("quiet", nullcontext()), ("one core busy", busy_core())):
            with beside:
                durations = step_durations(walks, repeats)
            rows += [{"load": load, "threads": threads, **percentiles_ms(durations[threads])} for threads in THREADS]
    finally:
        torch.set_num_threads(default_threads)
    return rows


def run(quick: bool = False, out: Path | None = None) -> dict:
    """Measure in a child process, print the figures and write the ``threads`` entry."""
    out = results_path(quick, out)
    info = machine()
    print(f"threads (planner step on 1 and 2 torch threads, quiet and beside a busy process), "
          f"{describe_machine(info)}", flush=True)
    # The child inherits GOMP_SPINCOUNT: importing hapfi_ros.nodes set it as for the nodes, unless it was set.
    child = subprocess.run([sys.executable, __file__, "--worker", *(["--quick"] if quick else [])],
                           cwd=Path(__file__).parent, capture_output=True, text=True, check=False)
    if child.returncode != 0:
        raise SystemExit(f"threads worker failed ({child.returncode}):\n{child.stderr[-2000:]}")
    output = child.stdout.strip().splitlines()
    if not output:
        raise SystemExit(f"threads worker printed nothing:\n{child.stderr[-2000:]}")
    rows = json.loads(output[-1])
    for row in rows:
        print(f"  {row['load']:13s} {row['threads']} thread{'s' if row['threads'] > 1 else ' '}: "
              f"p50 {row['p50_ms']:8.2f} ms, p99 {row['p99_ms']:8.2f} ms", flush=True)
    by_key = {(row["load"], row["threads"]): row["p50_ms"] for row in rows}
    result = {"machine": info, "quick": quick, "row": "full", "preset": "small",
              "gomp_spincount": os.environ["GOMP_SPINCOUNT"], "rows": rows,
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
