"""Issue 29 item 4: what the torch-free planner saves. A fresh python process per run builds the planner of an
exported checkpoint (``StreamingPlanner.from_checkpoint``) with each engine and plans one bundled-bag step; it
reports the time to build the planner (imports included) and to its first step, its peak RSS (VmHWM of
/proc/self/status: ``resource.getrusage``'s maxrss keeps the forking parent's peak across exec on Linux), and the
installed size of the distributions its imports came from
(``importlib.metadata``: every file each distribution installed, its bundled libraries included). The
onnxruntime process cannot import torch.

    hapfi export --checkpoint DIR    # a copy of models/hapfi-full
    .venv/bin/python benchmarks/engine_startup.py DIR [--runs 3]

Prints its figures and writes nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np
from common import bundled_episodes

ENGINES = ("torch", "onnxruntime")
CHILD = """
import json, sys, time
started = time.perf_counter()
at_start = set(sys.modules)  # the interpreter's own (site, the .pth hooks): not the planner's
folder, engine, frame = sys.argv[1:4]
if engine == "onnxruntime":
    sys.modules["torch"] = None  # import torch: ImportError
import numpy as np
from hapfi_ros.streaming import StreamingPlanner
planner = StreamingPlanner.from_checkpoint(folder, engine, threads=1)
built = time.perf_counter()
step = np.load(frame, allow_pickle=False)
planner.reset(str(step["instruction"]))
planner.step(step["image"], json.loads(str(step["detections"])), int(step["width"]), int(step["height"]))
stepped = time.perf_counter()
print(json.dumps({"build_s": built - started, "first_step_s": stepped - built,
                  "maxrss_mb": int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0]) / 1024,
                  "modules": sorted({name.split(".")[0] for name, module in sys.modules.items()
                                     if module and name not in at_start})}))
"""


def distribution_sizes(modules: list[str]) -> dict[str, int]:
    """Installed bytes of each distribution that provides one of the top-level ``modules`` (not hapfi_ros)."""
    providers = metadata.packages_distributions()
    names = {dist for module in modules for dist in providers.get(module, []) if dist != "hapfi_ros"}
    sizes = {}
    for name in sorted(names):
        files = metadata.distribution(name).files or []
        sizes[name] = sum(path.stat().st_size for path in (file.locate() for file in files) if path.is_file())
    return sizes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path, help="an exported checkpoint folder (hapfi export)")
    parser.add_argument("--runs", type=int, default=3, help="fresh processes per engine, alternating (default 3)")
    arguments = parser.parse_args()
    episode = bundled_episodes()[0]
    step = episode.steps[0]
    root = Path(__file__).resolve().parents[1]
    results: dict[str, list[dict]] = {engine: [] for engine in ENGINES}
    with tempfile.TemporaryDirectory() as folder:
        frame = Path(folder) / "frame.npz"
        np.savez(frame, instruction=episode.instruction, image=step.image, width=step.detections["width"],
                 height=step.detections["height"], detections=json.dumps(step.detections["detections"]))
        for _ in range(arguments.runs):
            for engine in ENGINES:
                started = time.perf_counter()
                child = subprocess.run([sys.executable, "-c", CHILD, str(arguments.checkpoint), engine, str(frame)],
                                       capture_output=True, text=True, check=True, cwd=root,
                                       env={**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"})
                result = json.loads(child.stdout.splitlines()[-1])
                result["process_s"] = time.perf_counter() - started
                results[engine].append(result)
    print(f"engine start-up, {arguments.runs} fresh processes per engine, load {os.getloadavg()[0]:.2f}; medians:")
    for engine, runs in results.items():
        sizes = distribution_sizes(runs[0]["modules"])
        figures = {key: statistics.median(run[key] for run in runs)
                   for key in ("build_s", "first_step_s", "process_s", "maxrss_mb")}
        print(f"  {engine:12s} build {figures['build_s']:.2f} s, first step {figures['first_step_s'] * 1e3:.0f} ms, "
              f"process start to exit {figures['process_s']:.2f} s, peak RSS {figures['maxrss_mb']:.0f} MB; "
              f"imports from {len(sizes)} distributions, {sum(sizes.values()) / 2**20:.0f} MB installed")
        print("    " + ", ".join(f"{name} {size / 2**20:.1f}" for name, size in
                                 sorted(sizes.items(), key=lambda item: -item[1]) if size >= 2**20) + " (MB)")


if __name__ == "__main__":
    main()
