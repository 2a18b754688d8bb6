"""Shared pieces of the benchmarks: the machine's description, timing statistics, random checkpoints, inputs.

Every benchmark script imports this module from its own folder (``python benchmarks/<script>.py``).
Figures are medians and percentiles of repeated measurements in one run; nothing here asserts a goal.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hapfi_ros.alfred.bags import find_episode_bags, read_episode_bag
from hapfi_ros.alfred.synth import SyntheticEpisode
from hapfi_ros.alfred.trajectories import Episode, load_episodes
from hapfi_ros.model.checkpoint import save_checkpoint
from hapfi_ros.model.config import preset_config
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.tokenizer import train_tokenizer

REPO = Path(__file__).resolve().parents[1]
BENCH_DIR = REPO / "benchmarks"
RESULTS = BENCH_DIR / "results.json"
#: --quick runs (tiny settings, figures not meant to be quoted) stay out of the repository.
QUICK_RESULTS = Path(tempfile.gettempdir()) / "hapfi-bench-quick" / "results.json"
BUNDLED_BAGS = REPO / "bags"
#: Sleep before a timed call, so that a thread pool spinning after the call before it (libgomp's after a
#: matmul, ONNX Runtime's after a step) does not take the second core from it.
SETTLE_S = 0.005
SHARED_ALFRED = REPO.parent / "shared" / "data" / "alfred"
TRAIN_TAR = SHARED_ALFRED / "alfred-json_2.1.0-train.tar.xz"
VALID_SEEN_TAR = SHARED_ALFRED / "alfred-json_2.1.0-valid_seen.tar.xz"


def machine() -> dict[str, Any]:
    """CPU model, cores, memory, load, torch version and threads: printed and stored with every figure."""
    cpu_model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    memory_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {
        "cpu": cpu_model, "cores": os.cpu_count(), "cores_usable": len(os.sched_getaffinity(0)),
        "memory_gib": round(memory_gib, 1), "load_average_1min": round(os.getloadavg()[0], 2),
        "python": platform.python_version(), "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS", ""),
        "niceness": os.nice(0),
    }


def describe_machine(info: dict[str, Any]) -> str:
    return (f"{info['cpu']}, {info['cores_usable']}/{info['cores']} cores, {info['memory_gib']} GiB, "
            f"torch {info['torch']} with {info['torch_threads']} thread(s), load {info['load_average_1min']}")


def percentiles_ms(seconds: list[float]) -> dict[str, float]:
    """p50, p99, mean, min and count of durations given in seconds, as milliseconds."""
    values = np.array(seconds) * 1e3
    return {"p50_ms": round(float(np.percentile(values, 50)), 3), "p99_ms": round(float(np.percentile(values, 99)), 3),
            "mean_ms": round(float(values.mean()), 3), "min_ms": round(float(values.min()), 3), "n": len(seconds)}


def time_calls(call: Callable[[], Any], repeats: int, warmup: int = 1) -> list[float]:
    """Durations (s) of ``repeats`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        call()
    durations = []
    for _ in range(repeats):
        started = time.perf_counter()
        call()
        durations.append(time.perf_counter() - started)
    return durations


def interleaved_durations(calls: dict[Any, Callable[[], Any]], repeats: dict[Any, int],
                          warmup: int) -> dict[Any, list[float]]:
    """Durations (s) of each call, timed round-robin (one call of each per round) so that a machine that
    speeds up or slows down during the run shifts every history length alike, not one of them."""
    for _ in range(warmup):
        for call in calls.values():
            call()
    durations: dict[Any, list[float]] = {key: [] for key in calls}
    for round_number in range(max(repeats.values())):
        for key, call in calls.items():
            if round_number < repeats[key]:
                started = time.perf_counter()
                call()
                durations[key].append(time.perf_counter() - started)
    return durations


def peak_rss_mib() -> float:
    """This process's peak resident set size so far (VmHWM; ru_maxrss where /proc is missing).

    VmHWM belongs to the process's own memory map; ru_maxrss keeps the parent's peak across fork + exec.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def current_rss_mib() -> float:
    """This process's resident set size now (from /proc/self/statm)."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def instruction_episodes() -> list[Episode]:
    """Real ALFRED valid_seen episodes when the shared data is there, else the repository's fixtures."""
    if VALID_SEEN_TAR.exists():
        return load_episodes(VALID_SEEN_TAR, "valid_seen")
    return load_episodes(REPO / "test" / "fixtures" / "alfred", "train")


def bundled_episodes() -> list[SyntheticEpisode]:
    """The bundled episode bags (300x300 rgb8 frames with detections), read back."""
    return [read_episode_bag(bag) for bag in find_episode_bags(BUNDLED_BAGS)]


def random_model(preset: str, row: str, seed: int = 0, **overrides: Any):
    """(HAPFI with random weights in eval mode, its tokenizer) for a preset and Table 1 row."""
    tokenizer = train_tokenizer(sorted({episode.instruction for episode in instruction_episodes()}))
    config = preset_config(preset, row, text_vocab_size=tokenizer.get_vocab_size(), **overrides)
    torch.manual_seed(seed)
    return HAPFI(config, load_pretrained=False).eval(), tokenizer


def random_checkpoint(folder: Path, preset: str, row: str, **overrides: Any) -> Path:
    """A random-weight checkpoint folder written with save_checkpoint (the benchmarks never use shipped models)."""
    model, tokenizer = random_model(preset, row, **overrides)
    save_checkpoint(folder, model, tokenizer, metadata={"benchmark": "random weights"})
    return folder


def top_ops(work: Callable[[], Any], count: int) -> list[dict[str, Any]]:
    """The ``count`` torch ops with the most self CPU time while ``work()`` runs (torch.profiler), each with
    its milliseconds, share of all ops' self time and calls."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as profiler:
        work()
    events = [event for event in profiler.key_averages() if event.self_cpu_time_total > 0]
    total = sum(event.self_cpu_time_total for event in events)
    events.sort(key=lambda event: event.self_cpu_time_total, reverse=True)
    return [{"op": event.key, "self_ms": round(event.self_cpu_time_total / 1e3, 2),
             "share": round(100 * event.self_cpu_time_total / total, 1), "calls": event.count}
            for event in events[:count]]


def median(values: list[float]) -> float:
    return float(statistics.median(values))


def save_result(name: str, result: dict[str, Any], path: Path = RESULTS) -> None:
    """Store one benchmark's result under ``name`` in results.json (other entries kept)."""
    data = load_results(path)
    data[name] = result
    write_results(data, path)


def write_results(data: dict[str, Any], path: Path = RESULTS) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def load_results(path: Path = RESULTS) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.exists() else {}


def standard_arguments(description: str):
    """The argument parser every script shares: --quick (tiny settings) and --out (the JSON file)."""
    import argparse

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--quick", action="store_true", help="tiny settings: only check that the script works")
    parser.add_argument("--out", type=Path, help=f"results JSON (default {RESULTS}; with --quick {QUICK_RESULTS})")
    return parser


def results_path(quick: bool, out: Path | None) -> Path:
    """Where a run writes: ``out`` when given, else results.json, or a temp file for --quick runs."""
    path = out if out is not None else QUICK_RESULTS if quick else RESULTS
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def ros_environment(log_dir: Path) -> dict[str, str]:
    """Environment for the benchmark's ROS processes: an own domain, discovery on this machine only."""
    domain = 90 + os.getpid() % 12  # the tests use domains 30..89
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                ROS_LOG_DIR=str(log_dir), RCUTILS_LOGGING_BUFFERED_STREAM="0", PYTHONUNBUFFERED="1")


@contextlib.contextmanager
def planner_process(checkpoint: Path, env: dict[str, str], log: Path, *parameters: str):
    """The ``planner`` entry point as a subprocess, ready (waiting for an instruction), stopped with SIGINT."""
    executable = Path(sys.executable).parent / "planner"
    if not executable.exists():
        raise FileNotFoundError(f"{executable} missing: install the package (make setup)")
    with log.open("w") as output:
        process = subprocess.Popen([str(executable), "--ros-args", "-p", f"checkpoint:={checkpoint}", *parameters],
                                   env=env, stdout=output, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while "waiting for an instruction" not in log.read_text():
            if process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the planner did not start:\n{log.read_text()[-2000:]}")
            time.sleep(0.05)
        yield process
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
