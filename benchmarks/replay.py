"""Issue 6 item 4: replay throughput of the bundled bags through player + planner against the model alone.

The planner (``planner`` entry point, random-weight ``small`` full-row checkpoint) and the player
(``alfred_player --episode bags/ --record ...``) run as two processes over Fast DDS, as ``hapfi demo``
runs them. The per-step replay time is the interval between consecutive sub-goals the player records
within an episode (its plan bag, read back with rosbags): everything a step costs, from the executed
report and the frame's publish to the answer's recording. The model's own time is the ``inference_ms``
each recorded sub-goal carries (HAPFI's step on that frame in the planner process); for comparison the
same steps also run in this process with ``StreamingPlanner`` ("model alone here").
Goal: (replay - inference) per step <= item 3's ROS overhead p50 + 2 ms.

    .venv/bin/python benchmarks/replay.py [--quick]
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import (
    BUNDLED_BAGS,
    bundled_episodes,
    describe_machine,
    load_results,
    machine,
    percentiles_ms,
    planner_process,
    random_checkpoint,
    results_path,
    ros_environment,
    save_result,
    standard_arguments,
)
from ros_overhead import HISTORY_LENGTH, model_alone_ms

from hapfi_ros.alfred.bags import find_episode_bags, iter_bag_messages


def recorded_intervals(record: Path) -> dict[str, list[tuple[float, float]]]:
    """(seconds since the previous recorded sub-goal, the step's inference seconds) for each step of each
    episode but its first."""
    answers: dict[str, list[tuple[int, float]]] = {}
    for topic, stamp_ns, message in iter_bag_messages(record):
        if topic == "hapfi/subgoal":
            reply = json.loads(message.data)
            answers.setdefault(reply["episode"], []).append((stamp_ns, reply["inference_ms"] / 1e3))
    return {episode: [((b - a) / 1e9, inference_s) for (a, _), (b, inference_s) in zip(steps, steps[1:],
                                                                                      strict=False)]
            for episode, steps in answers.items()}


def run(quick: bool = False, out: Path | None = None) -> dict:
    out = results_path(quick, out)
    info = machine()
    print(f"replay throughput (player + planner vs model alone), {describe_machine(info)}", flush=True)
    bags = find_episode_bags(BUNDLED_BAGS)[:2 if quick else None]
    episodes = bundled_episodes()[:len(bags)]
    with tempfile.TemporaryDirectory(prefix="hapfi-bench-replay-") as folder:
        folder = Path(folder)
        checkpoint = random_checkpoint(folder / "checkpoint", "small", "full")
        alone = [times[1:] for times in model_alone_ms(checkpoint, episodes)]
        play = folder / "play"
        play.mkdir()
        for bag in bags:
            (play / bag.name).symlink_to(bag)
        env = ros_environment(folder / "ros_log")
        with planner_process(checkpoint, env, folder / "planner.log", "-p", f"history_length:={HISTORY_LENGTH}"):
            started = time.perf_counter()
            player = subprocess.run([str(Path(sys.executable).parent / "alfred_player"), "--episode", str(play),
                                     "--record", str(folder / "plans"), "--timeout", "60"],
                                    env=env, capture_output=True, text=True, timeout=600)
            wall_s = time.perf_counter() - started
        if player.returncode != 0:
            raise RuntimeError(f"alfred_player failed ({player.returncode}):\n{player.stderr[-2000:]}")
        intervals = recorded_intervals(folder / "plans")
    replay = [interval for episode in episodes for interval, _ in intervals[episode.episode_id]]
    inference = [seconds for episode in episodes for _, seconds in intervals[episode.episode_id]]
    model = [ms / 1e3 for times in alone for ms in times]
    steps = sum(len(episode.steps) for episode in episodes)
    replay_ms, inference_ms, model_ms = (sum(values) / len(values) * 1e3 for values in (replay, inference, model))
    result = {"machine": info, "quick": quick, "checkpoint": "random small full row", "episodes": len(episodes),
              "steps": steps, "timed_steps": len(replay),
              "replay_steps_per_s": round(1e3 / replay_ms, 1), "inference_steps_per_s": round(1e3 / inference_ms, 1),
              "model_alone_here_steps_per_s": round(1e3 / model_ms, 1),
              "replay_step": percentiles_ms(replay), "inference_step": percentiles_ms(inference),
              "model_alone_here_step": percentiles_ms(model),
              "difference_per_step_ms": round(replay_ms - inference_ms, 3),
              "difference_from_model_alone_here_ms": round(replay_ms - model_ms, 3),
              "player_wall_s_with_startup": round(wall_s, 2),
              "player_steps_per_s_with_startup": round(steps / wall_s, 1)}
    overhead = load_results(out).get("ros_overhead", {}).get("overhead", {}).get("p50_ms")
    if overhead is not None:
        result["allowed_difference_ms"] = round(overhead + 2.0, 3)
        result["goal_difference_le_overhead_plus_2ms"] = result["difference_per_step_ms"] <= overhead + 2.0
    print(f"  replay {result['replay_steps_per_s']:.1f} steps/s (mean {replay_ms:.2f} ms/step, p50 "
          f"{result['replay_step']['p50_ms']:.2f}), its inference {result['inference_steps_per_s']:.1f} steps/s "
          f"(mean {inference_ms:.2f} ms/step); difference {result['difference_per_step_ms']:.2f} ms/step"
          + (f" (goal <= {result['allowed_difference_ms']:.2f})" if overhead is not None else ""))
    print(f"  model alone here {result['model_alone_here_steps_per_s']:.1f} steps/s (mean {model_ms:.2f} ms/step): "
          f"replay - that = {result['difference_from_model_alone_here_ms']:.2f} ms/step")
    print(f"  player process: {steps} steps in {wall_s:.1f} s with start-up "
          f"({result['player_steps_per_s_with_startup']} steps/s)")
    save_result("replay", result, out)
    return result


if __name__ == "__main__":
    arguments = standard_arguments(__doc__.split("\n\n")[0]).parse_args()
    run(arguments.quick, arguments.out)
