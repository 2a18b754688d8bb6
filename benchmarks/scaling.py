"""Issue 6 item 6: how per-step time and memory grow with episode length and history length.

- Episode length: one 200-step episode through ``StreamingPlanner`` (``small`` full row, l = 4), each step
  followed by its executed report, so the sub-goal history grows; time and resident memory per step.
- History length: cached per-step time for l = 1 .. 200 (window full, the same six sub-goals executed), and
  the history buffer's size.
- Long run: 10,000 steps (episodes of 50 steps, reset between them) with resident memory sampled every
  500 steps, and one 2,000-step episode; both with a narrow random model on one torch thread (the planner's
  bookkeeping is what is measured; the model's cost does not change with the step count).

    .venv/bin/python benchmarks/scaling.py [--quick]
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from common import (
    bundled_episodes,
    current_rss_mib,
    describe_machine,
    machine,
    percentiles_ms,
    random_model,
    results_path,
    save_result,
    standard_arguments,
    time_calls,
)
from latency import Frames, prepared_planners

from hapfi_ros.streaming import StreamingPlanner

NARROW = {"vision_width": 32, "rgb_layers": 1, "rgb_heads": 2, "rgb_mlp": 64, "box_layers": 1, "box_heads": 2,
          "box_mlp": 64, "stage2_layers": 1, "stage2_heads": 2, "stage2_mlp": 64, "text_width": 32, "text_layers": 1,
          "text_heads": 2, "text_mlp": 64, "fusion_width": 32, "fusion_heads": 2, "head_hidden": 32}
EPISODE_POINTS = (1, 10, 25, 50, 100, 150, 200)


def run_episode(planner: StreamingPlanner, frames: Frames, experts: list, steps: int, instruction: str,
                reset: int | None = None, sample_every: int = 1) -> list[tuple[int, float, float]]:
    """(step number from 1, seconds, RSS MiB) of every ``sample_every``-th step; reset every ``reset`` steps."""
    samples = []
    planner.reset(instruction)
    for number in range(1, steps + 1):
        if reset and number > 1 and (number - 1) % reset == 0:
            planner.reset(instruction)
        started = time.perf_counter()
        planner.step(*frames.next())
        elapsed = time.perf_counter() - started
        planner.executed(experts[number % len(experts)])
        if number % sample_every == 0 or number == 1:
            samples.append((number, elapsed, current_rss_mib()))
    return samples


def at_points(samples: list[tuple[int, float, float]], points: tuple[int, ...], window: int = 2) -> list[dict]:
    """Median step time around each point (+-window steps) and the RSS there."""
    by_step = {number: (elapsed, rss) for number, elapsed, rss in samples}
    rows = []
    for point in points:
        near = [by_step[n][0] for n in range(point - window, point + window + 1) if n in by_step]
        rows.append({"step": point, "p50_ms": round(float(np.median(near)) * 1e3, 3),
                     "rss_mib": round(by_step[point][1], 1)})
    return rows


def run(quick: bool = False, out: Path | None = None) -> dict:
    out = results_path(quick, out)
    info = machine()
    print(f"scaling (episode length, history length, 10,000 steps), {describe_machine(info)}", flush=True)
    episodes = bundled_episodes()
    experts = [step.expert for episode in episodes for step in episode.steps]
    instruction = episodes[0].instruction
    frames = Frames(episodes)
    model, tokenizer = random_model("small", "full")

    planner = StreamingPlanner(model, tokenizer, 4)
    run_episode(planner, frames, experts, 5, instruction)  # warm-up
    samples = run_episode(planner, frames, experts, 200, instruction)
    episode_rows = at_points(samples, EPISODE_POINTS)
    for row in episode_rows:
        print(f"  episode step {row['step']:4d}: {row['p50_ms']:8.2f} ms/step, RSS {row['rss_mib']:7.1f} MiB")

    history_rows = []
    config = model.config
    for length in ((1, 16, 200) if quick else (1, 2, 4, 8, 16, 32, 64, 128, 200)):
        planner, _ = prepared_planners(model, tokenizer, episodes[0], length, frames)  # window full
        timing = percentiles_ms(time_calls(lambda planner=planner: planner.step(*frames.next()), 3 if quick else 20))
        buffer_mib = (length + 1) * config.num_patches * config.vision_width * 8 / 2**20  # float64 frames + sum
        history_rows.append({"history_length": length, "cached": timing, "buffer_mib": round(buffer_mib, 2)})
        print(f"  history l={length:4d}: p50 {timing['p50_ms']:8.2f} ms p99 {timing['p99_ms']:8.2f} ms, "
              f"buffer {buffer_mib:6.2f} MiB", flush=True)

    narrow_model, narrow_tokenizer = random_model("small", "full", **NARROW)
    long_steps, episode_steps = (1_000, 200) if quick else (10_000, 2_000)
    planner = StreamingPlanner(narrow_model, narrow_tokenizer, 4)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the narrow model's ops are too small for two threads (they only wait for each other)
    run_episode(planner, frames, experts, 50, instruction)  # warm-up
    started = time.perf_counter()
    long_run = run_episode(planner, frames, experts, long_steps, instruction, reset=50, sample_every=500)
    long_s = time.perf_counter() - started
    memory = [{"step": number, "rss_mib": round(rss, 1)} for number, _, rss in long_run]
    settled = [rss for number, _, rss in long_run if number >= long_steps // 10] or [long_run[-1][2]]
    growth = settled[-1] - settled[0]
    print(f"  {long_steps} steps (50-step episodes): RSS {memory[0]['rss_mib']:.1f} -> {memory[-1]['rss_mib']:.1f} "
          f"MiB (growth after the first tenth {growth:+.1f} MiB), {long_steps / long_s:.0f} steps/s", flush=True)
    one_episode = run_episode(planner, frames, experts, episode_steps, instruction, sample_every=1)
    points = tuple(p for p in (1, 100, 200, 500, 1000, 2000) if p <= episode_steps)
    one_episode_rows = at_points(one_episode, points)
    torch.set_num_threads(threads)
    for row in one_episode_rows:
        print(f"  one {episode_steps}-step episode, step {row['step']:5d}: {row['p50_ms']:7.2f} ms/step, "
              f"RSS {row['rss_mib']:7.1f} MiB")
    result = {"machine": info, "quick": quick, "row": "full",
              "episode_length": {"preset": "small", "history_length": 4, "points": episode_rows},
              "history_length": {"preset": "small", "rows": history_rows},
              "long_run": {"model": "narrow random full row", "threads": 1, "steps": long_steps, "episode_steps": 50,
                           "rss_samples": memory, "rss_growth_after_first_tenth_mib": round(growth, 2),
                           "steps_per_s": round(long_steps / long_s, 1), "goal_flat": abs(growth) <= 5.0},
              "one_long_episode": {"model": "narrow random full row", "steps": episode_steps,
                                   "points": one_episode_rows}}
    save_result("scaling", result, out)
    return result


if __name__ == "__main__":
    arguments = standard_arguments(__doc__.split("\n\n")[0]).parse_args()
    run(arguments.quick, arguments.out)
