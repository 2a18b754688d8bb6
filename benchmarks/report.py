"""The figures of benchmarks/results.json as Markdown, written into benchmarks/README.md by a full run.

    .venv/bin/python benchmarks/report.py [--results FILE] [--print]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from common import BENCH_DIR, RESULTS, describe_machine, load_results
from flops import PEAK_SIZE
from ros_overhead import FIGURES

README = BENCH_DIR / "README.md"
START, END = "<!-- figures:start -->", "<!-- figures:end -->"


def _yes(value: Any) -> str:
    return "n/a" if value is None else "**yes**" if value else "**no**"


def _table(header: list[str], rows: list[list[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return lines + [""]


def goals(results: dict) -> list[list[Any]]:
    """(item, goal, measured, met) for every goal of the issue that the results hold."""
    rows = []
    small = results.get("latency", {}).get("presets", {}).get("small", {})
    paper = results.get("latency", {}).get("presets", {}).get("paper", {})
    if "cached_l64_over_l1" in small:
        rows.append([1, "small: cached l=64 within 1.15x of l=1", f"{small['cached_l64_over_l1']:.3f}x",
                     _yes(small["goal_flat_within_1.15x"])])
    for name, preset in (("small", small), ("paper", paper)):
        if "naive_over_cached_l16" in preset:
            rows.append([1, f"{name}: cached >= 10x faster than naive at l=16",
                         f"{preset['naive_over_cached_l16']:.1f}x", _yes(preset["goal_10x_at_l16"])])
    flops = results.get("flops", {}).get("presets", {}).get("paper")
    if flops:
        rows.append([2, "paper: measured within 2x of ideal", f"{flops['measured_over_ideal']:.2f}x",
                     _yes(flops["goal_within_2x_of_ideal"])])
    ros = results.get("ros_overhead")
    if ros:
        overhead = ros["overhead"]
        rows.append([3, "ROS overhead p50 <= 3 ms", f"{overhead['p50_ms']:.2f} ms", _yes(ros["goal_p50_le_3ms"])])
        rows.append([3, "ROS overhead p99 <= 10 ms", f"{overhead['p99_ms']:.2f} ms", _yes(ros["goal_p99_le_10ms"])])
    replay = results.get("replay")
    if replay and "allowed_difference_ms" in replay:
        allowed = replay["allowed_difference_ms"]
        rows.append([4, f"replay - inference per step <= overhead p50 + 2 ms ({allowed:.2f} ms)",
                     f"{replay['difference_per_step_ms']:.2f} ms",
                     _yes(replay["goal_difference_le_overhead_plus_2ms"])])
    training = results.get("training")
    if training:
        rows.append([5, "small language row: one epoch of ALFRED train <= 10 min",
                     f"{training['small_lang_epoch_projected_s']:.0f} s (projected)",
                     _yes(training["goal_lang_epoch_within_600s"])])
    scaling = results.get("scaling", {}).get("long_run")
    if scaling:
        rows.append([6, f"memory flat over {scaling['steps']} planner steps",
                     f"{scaling['rss_growth_after_first_tenth_mib']:+.1f} MiB", _yes(scaling["goal_flat"])])
    run = results.get("run")
    if run and not run.get("quick"):
        rows.append(["all", "`make bench` under 10 minutes", f"{run['total_s']:.0f} s", _yes(run["total_s"] <= 600)])
    return rows


def markdown(results: dict) -> str:
    lines: list[str] = []
    run = results.get("run", {})
    info = run.get("machine") or next((entry["machine"] for entry in results.values() if "machine" in entry), None)
    if info:
        lines += [f"Machine: {describe_machine(info)} (niceness {info['niceness']}); "
                  f"finished {run.get('finished_utc', '?')}, {run.get('total_s', '?')} s in all"
                  + (" (**--quick**: tiny settings, not figures to quote)" if run.get("quick") else "") + ".", ""]
    lines += ["### Goals", ""] + _table(["item", "goal", "measured", "met"], goals(results))
    latency = results.get("latency")
    if latency:
        lines += ["### 1. Per-step latency, cached vs naive (full row)", "",
                  "![per-step latency against history length](latency_vs_history.png)", ""]
        rows = [[preset, row["history_length"], row["cached"]["p50_ms"], row["cached"]["p99_ms"],
                 row["naive"]["p50_ms"], row["naive"]["p99_ms"], f"{row['naive_over_cached_p50']:.1f}x"]
                for preset, result in latency["presets"].items() for row in result["rows"]]
        lines += _table(["preset", "l", "cached p50 ms", "cached p99 ms", "naive p50 ms", "naive p99 ms",
                         "naive/cached"], rows)
    flops = results.get("flops")
    if flops:
        lines += ["### 2. FLOPs per step against the machine", "",
                  f"Dense float32 matmul, best of each: {flops['matmul_gflops']} GFLOP/s. Ideal time = FLOPs / the "
                  f"throughput of a {PEAK_SIZE}x{PEAK_SIZE} matmul timed in the same round as each step; "
                  "measured/ideal is the median over the rounds.", ""]
        rows = [[preset, result["gflops_per_step"], result["step"]["p50_ms"], result["matmul_gflops_p50"],
                 result["ideal_ms_at_p50_matmul"], f"{result['measured_over_ideal']:.2f}x",
                 result["matmul_gflops_best"], f"{result['measured_over_ideal_at_best_matmul']:.2f}x",
                 result["achieved_gflops"]]
                for preset, result in flops["presets"].items()]
        lines += _table(["preset", "GFLOP/step", "p50 ms", "matmul GFLOP/s (p50)", "ideal ms", "measured/ideal",
                         "best matmul GFLOP/s", "measured/ideal at best", "GFLOP/s achieved"], rows)
    ros = results.get("ros_overhead")
    if ros:
        lines += ["### 3. ROS overhead (frame publish -> sub-goal, planner process, Fast DDS)", ""]
        lines += _table(["", "p50 ms", "p99 ms", "steps"],
                        [[key.replace("_", " "), ros[key]["p50_ms"], ros[key]["p99_ms"], ros[key]["n"]]
                         for key in (*FIGURES, "echo_round_trip") if key in ros])
    replay = results.get("replay")
    if replay:
        lines += ["### 4. Replay throughput (bundled bags)", "",
                  f"player + planner {replay['replay_steps_per_s']} steps/s "
                  f"(p50 {replay['replay_step']['p50_ms']} ms), the planner's inference on those steps "
                  f"{replay['inference_steps_per_s']} steps/s (p50 {replay['inference_step']['p50_ms']} ms); "
                  f"difference {replay['difference_per_step_ms']} ms per step over {replay['timed_steps']} steps "
                  f"({replay['difference_from_model_alone_here_ms']} ms against the model alone in the benchmark "
                  f"process, {replay['model_alone_here_steps_per_s']} steps/s); "
                  f"the player process, start-up included: {replay['player_steps_per_s_with_startup']} steps/s.", ""]
    training = results.get("training")
    if training:
        lines += ["### 5. Training", ""]
        rows = [[row["preset"], row["row"], row["parameters_m"], row["samples_per_s"],
                 row["samples_per_s_with_batch_build"], sum(row["batch_steps"]), row["peak_rss_mib"],
                 row["peak_training_mib"]] for row in training["rows"]]
        lines += _table(["preset", "row", "M params", "samples/s", "with batch build", "timed steps",
                         "peak RSS MiB", "training MiB"], rows)
        lines += [f"One epoch of the small language row over ALFRED train ({training['alfred_train_steps']} steps): "
                  f"{training['small_lang_epoch_projected_s']:.0f} s projected.", ""]
    scaling = results.get("scaling")
    if scaling:
        lines += ["### 6. Scaling", ""]
        lines += _table(["episode step (small, l=4)", "p50 ms", "RSS MiB"],
                        [[row["step"], row["p50_ms"], row["rss_mib"]] for row in scaling["episode_length"]["points"]])
        lines += _table(["history length l (small)", "cached p50 ms", "cached p99 ms", "buffer MiB"],
                        [[row["history_length"], row["cached"]["p50_ms"], row["cached"]["p99_ms"], row["buffer_mib"]]
                         for row in scaling["history_length"]["rows"]])
        long_run = scaling["long_run"]
        samples = long_run["rss_samples"]
        lines += [f"{long_run['steps']} steps in {long_run['episode_steps']}-step episodes ({long_run['model']}): RSS "
                  f"{samples[0]['rss_mib']} -> {samples[-1]['rss_mib']} MiB, growth after the first tenth "
                  f"{long_run['rss_growth_after_first_tenth_mib']:+.1f} MiB, {long_run['steps_per_s']} steps/s.", ""]
        lines += _table([f"one {scaling['one_long_episode']['steps']}-step episode, step", "p50 ms", "RSS MiB"],
                        [[row["step"], row["p50_ms"], row["rss_mib"]] for row in scaling["one_long_episode"]["points"]])
    threads = results.get("threads")
    if threads:
        lines += ["### 7. Torch threads (the planner's `threads` parameter)", "",
                  f"`StreamingPlanner.step`, random {threads['preset']} {threads['row']} row, GOMP_SPINCOUNT "
                  f"{threads['gomp_spincount']}; 2 threads / 1 thread at p50: quiet "
                  f"{threads['quiet_two_over_one_p50']:.2f}x, one core busy {threads['busy_two_over_one_p50']:.2f}x.",
                  ""]
        lines += _table(["load", "threads", "p50 ms", "p99 ms", "steps"],
                        [[row["load"], row["threads"], row["p50_ms"], row["p99_ms"], row["n"]]
                         for row in threads["rows"]])
    return "\n".join(lines).rstrip() + "\n"


def update_readme(results: dict, readme: Path = README) -> None:
    """Replace the figures block of the README (between its markers) with the results' figures."""
    text = readme.read_text()
    if START not in text or END not in text:
        raise ValueError(f"{readme} lacks the {START} ... {END} markers")
    before, rest = text.split(START, 1)
    _, after = rest.split(END, 1)
    readme.write_text(f"{before}{START}\n{markdown(results)}{END}{after}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--print", action="store_true", help="print the Markdown instead of updating the README")
    arguments = parser.parse_args()
    figures = load_results(arguments.results)
    if arguments.print:
        print(markdown(figures))
    else:
        update_readme(figures)
