"""Issue 29 item 4's equality check: every step's prediction of a shipped checkpoint on the bundled bags.

Each bag is stepped with ``StreamingPlanner`` (l = its own and 1, 16), one step per frame, the expert's sub-goal
executed after each (teacher-forced history), once with each torch thread count. Per step it writes the predicted
sub-goal and the hex digest of the three heads' float32 logits, so that two code versions compare bit for bit:

    PYTHONPATH=/tmp/hapfi-before .venv/bin/python benchmarks/step_predictions.py --out /tmp/before.json
    .venv/bin/python benchmarks/step_predictions.py --out /tmp/after.json --compare /tmp/before.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import torch
from common import bundled_episodes

from hapfi_ros.model.checkpoint import load_checkpoint
from hapfi_ros.model.heads import HEADS
from hapfi_ros.paths import find_shipped_model
from hapfi_ros.streaming import StreamingPlanner

HISTORY_LENGTHS = (None, 1, 16)   # None: the checkpoint's own


def predictions(checkpoint: str, threads: tuple[int, ...] = (1, 2)) -> dict:
    """{"threads=T l=L bag": [[sub-goal, logits digest] per step]} for every thread count and history length."""
    model, tokenizer, _ = load_checkpoint(find_shipped_model(checkpoint))
    episodes = bundled_episodes()
    steps = {}
    for count in threads:
        torch.set_num_threads(count)
        for history_length in HISTORY_LENGTHS:
            planner = StreamingPlanner(model, tokenizer, history_length)
            for episode in episodes:
                planner.reset(episode.instruction)
                kept = steps[f"threads={count} l={planner.history_length} {episode.episode_id}"] = []
                for step in episode.steps:
                    message = step.detections
                    prediction = planner.step(step.image, message["detections"], message["width"], message["height"])
                    logits = np.concatenate([prediction.logits[name].astype(np.float32) for name in HEADS])
                    kept.append([str(prediction.subgoal), hashlib.sha256(logits.tobytes()).hexdigest()[:16]])
                    planner.executed(step.expert)
    return steps


def compare(new: dict, old: dict) -> tuple[int, int, int]:
    """(steps, steps with the same sub-goal, steps with bit-identical logits) over the keys both have."""
    if new.keys() != old.keys():
        raise SystemExit(f"different runs: {sorted(set(new) ^ set(old))[:4]}")
    pairs = [(a, b) for key in old for a, b in zip(new[key], old[key], strict=True)]
    return len(pairs), sum(a[0] == b[0] for a, b in pairs), sum(a[1] == b[1] for a, b in pairs)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="hapfi-full", help="a folder or a shipped name (default hapfi-full)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts (default 1 2)")
    parser.add_argument("--out", type=Path, required=True, help="JSON file written")
    parser.add_argument("--compare", type=Path, help="a file written before: exit 1 unless every step is identical")
    arguments = parser.parse_args()
    steps = predictions(arguments.checkpoint, tuple(arguments.threads))
    arguments.out.write_text(json.dumps(steps, indent=0))
    print(f"{sum(map(len, steps.values()))} steps ({len(steps)} runs of a bag) -> {arguments.out}")
    if arguments.compare is None:
        return 0
    total, same_subgoal, same_logits = compare(steps, json.loads(arguments.compare.read_text()))
    print(f"against {arguments.compare}: {same_subgoal}/{total} the same sub-goal, {same_logits}/{total} "
          "bit-identical logits")
    return 0 if same_subgoal == same_logits == total else 1


if __name__ == "__main__":
    sys.exit(main())
