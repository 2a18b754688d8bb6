"""``hapfi score``: score recorded plan bags offline (the player's ``--record`` output)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hapfi_ros.commands.common import print_json_last
from hapfi_ros.commands.evaluate import step_kind_table
from hapfi_ros.recording import read_plan_bags
from hapfi_ros.subgoal import InvalidInput
from hapfi_ros.training.metrics import format_table


def register(subparsers: argparse._SubParsersAction) -> None:
    score = subparsers.add_parser("score", help="score recorded plan bags (Table 1 metric, recovery steps included)")
    score.add_argument("bags", nargs="+", metavar="BAG", help="plan bag folders written by alfred_player --record")
    score.add_argument("--name", default="hapfi_planner", help="row name in the table (default hapfi_planner)")
    score.add_argument("--json", action="store_true", help="also print one JSON object as the last line")
    score.set_defaults(func=run_score)


def run_score(args: argparse.Namespace) -> int:
    pairer = read_plan_bags([Path(bag) for bag in args.bags])
    records = pairer.records()
    if not records:
        raise InvalidInput(f"no step of {', '.join(args.bags)} has both a hapfi/subgoal and its "
                           "alfred/expert_subgoal; record plan bags with `alfred_player --record OUT`")
    summary = pairer.scorer().summary("recorded")
    summary.update(bags=len(args.bags), unanswered_steps=pairer.unanswered_steps,
                   unpaired_plans=pairer.unpaired_plans, duplicate_plans=pairer.duplicate_plans)
    print(f"{args.name} on {len(args.bags)} recorded bag(s) ({summary['episodes']} episodes, "
          f"{summary['steps']} steps)")
    print(format_table([(args.name, summary)]))
    if pairer.unanswered_steps or pairer.unpaired_plans:
        print(f"not scored: {pairer.unanswered_steps} expert steps without a plan, "
              f"{pairer.unpaired_plans} plans without an expert step")
    print("\nper task type:")
    print(format_table(sorted(summary["per_task_type"].items()), title="task type"))
    print("\nper step kind:")
    print(step_kind_table(summary))
    if args.json:
        print_json_last({**summary, "planner": args.name})
    return 0
