"""Issue 28 item 2: ALFRED's expert plan of every trajectory executed in the executor, without failures.

One run per trajectory (its annotations share plan and scene), the plan's sub-goals with ALFRED's instance of
each step (``Step.target``), as the expert's replay runs them (``closed_loop``). Prints the share of tasks
completed, every refusal by sub-goal and reason, and each failed trajectory with its refusals (the first
three besides ``already_there``); docs/closed_loop.md ("The executor against the data") reads them.
Goal: >= 99.5 % on train and on valid_seen in the scene world.

    .venv/bin/python benchmarks/expert_replay.py [--split train valid_seen] [--world scene|plan] [--alfred SRC]
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from pathlib import Path

from common import SHARED_ALFRED

from hapfi_ros.alfred.executor import EpisodeRun
from hapfi_ros.alfred.scene_world import WORLDS
from hapfi_ros.alfred.synth import load_scene_objects
from hapfi_ros.alfred.trajectories import Episode, load_episodes


def one_per_trajectory(episodes: list[Episode]) -> list[Episode]:
    """The first annotation of each trajectory."""
    first: dict[str, Episode] = {}
    for episode in episodes:
        first.setdefault(episode.task_id + episode.episode_id.split(":")[0], episode)
    return list(first.values())


def replay(episode: Episode, scenes: dict[str, list[str]], world: str | None) -> EpisodeRun:
    run = EpisodeRun(episode, scene_objects=scenes, world=world)
    for step in episode.steps:
        run.execute(step.subgoal, step.target)
    return run


def measure(source: Path, split: str, scenes: dict[str, list[str]], world: str | None) -> dict:
    start = time.perf_counter()
    episodes = one_per_trajectory(load_episodes(source, split))
    refusals: Counter[str] = Counter()
    failed = []
    for episode in episodes:
        run = replay(episode, scenes, world)
        refused = [taken for taken in run.steps_taken if "reason" in taken]
        refusals.update(f"{taken['subgoal'].split()[0]} {taken['reason']}" for taken in refused)
        outcome = run.outcome()
        if not outcome["success"]:
            failed.append({"episode": episode.episode_id, "task_type": episode.task_type, "world": run.world,
                           "conditions": f"{outcome['conditions_met']}/{outcome['conditions']}",
                           "refused": [f"{taken['step']} {taken['subgoal']}: {taken['reason']} ({taken['detail']})"
                                       for taken in refused if taken["reason"] != "already_there"][:3]})
    return {"split": split, "world": world or "scene where the episode carries its scene",
            "trajectories": len(episodes), "completed": len(episodes) - len(failed),
            "success": round(1 - len(failed) / len(episodes), 5), "seconds": round(time.perf_counter() - start, 1),
            "refusals": dict(refusals.most_common()), "failed": failed}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--split", nargs="+", default=["train", "valid_seen"])
    parser.add_argument("--world", choices=WORLDS, help="default: scene where the episode carries its scene")
    parser.add_argument("--alfred", type=Path, help="json_2.1.0 folder or the archive of each split "
                                                     f"(default: the archives in {SHARED_ALFRED})")
    parser.add_argument("--json", action="store_true", help="print the results as one JSON line at the end")
    args = parser.parse_args()
    scenes = load_scene_objects(SHARED_ALFRED / "scene_objects.json")
    results = []
    for split in args.split:
        source = args.alfred or SHARED_ALFRED / f"alfred-json_2.1.0-{split}.tar.xz"
        result = measure(source, split, scenes, args.world)
        results.append(result)
        print(f"{split} ({result['world']}): {result['completed']} of {result['trajectories']} trajectories "
              f"({100 * result['success']:.2f} %), {result['seconds']} s")
        print("  refusals:", ", ".join(f"{key} {count}" for key, count in result["refusals"].items()))
        for failure in result["failed"]:
            print(f"  {failure['episode']} {failure['task_type']} {failure['conditions']}:",
                  "; ".join(failure["refused"]) or "no refusal")
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
