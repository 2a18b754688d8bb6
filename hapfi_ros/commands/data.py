"""``hapfi data stats``: what a split of ALFRED holds, as sub-goal episodes."""

from __future__ import annotations

import argparse
from collections import Counter

from hapfi_ros.alfred.trajectories import LoadReport, load_episodes
from hapfi_ros.commands.common import add_alfred_args, add_navigate_arg, print_json_last
from hapfi_ros.vocab import ACTIONS


def register(subparsers: argparse._SubParsersAction) -> None:
    data = subparsers.add_parser("data", help="inspect ALFRED trajectories")
    commands = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND", required=True)
    stats = commands.add_parser("stats", help="counts of trajectories, annotations, steps, actions, task types")
    add_alfred_args(stats, split="train")
    add_navigate_arg(stats)
    stats.add_argument("--json", action="store_true", help="also print one JSON object as the last line")
    stats.set_defaults(func=run_stats)


def split_stats(alfred_dir: str, split: str, navigate_target: str = "location") -> dict:
    report = LoadReport()
    episodes = load_episodes(alfred_dir, split, navigate_target, report)
    lengths = [len(episode.steps) for episode in episodes]
    actions = Counter(step.subgoal.action for episode in episodes for step in episode.steps)
    return {
        "split": split, "navigate_target": navigate_target,
        "trajectories": report.trajectories,
        "skipped_without_plan": report.skipped_without_plan,
        "annotations": len(episodes),
        "steps": sum(lengths),
        "length_min": min(lengths, default=0), "length_max": max(lengths, default=0),
        "length_mean": round(sum(lengths) / len(lengths), 2) if lengths else 0.0,
        "actions": {action: actions[action] for action in ACTIONS},
        "task_types": dict(sorted(Counter(episode.task_type for episode in episodes).items())),
        "unmapped": sum(report.unmapped.values()),
        "unmapped_names": dict(report.unmapped),
    }


def run_stats(args: argparse.Namespace) -> int:
    stats = split_stats(args.alfred_dir, args.split, args.navigate_target)
    print(f"ALFRED {stats['split']} ({args.alfred_dir})")
    print(f"  trajectories   {stats['trajectories']:>8}  (skipped without plan: {stats['skipped_without_plan']})")
    print(f"  annotations    {stats['annotations']:>8}")
    print(f"  steps          {stats['steps']:>8}")
    print(f"  sequence length min {stats['length_min']}  mean {stats['length_mean']}  max {stats['length_max']}")
    print("  actions:")
    for action, count in stats["actions"].items():
        print(f"    {action:<16}{count:>8}")
    print("  task types (annotations):")
    for task, count in stats["task_types"].items():
        print(f"    {task:<36}{count:>6}")
    print(f"  unmapped targets {stats['unmapped']}" + (f": {stats['unmapped_names']}" if stats["unmapped"] else ""))
    if args.json:
        print_json_last(stats)
    return 0
