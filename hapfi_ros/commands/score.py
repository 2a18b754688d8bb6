"""``hapfi score``: score recorded plan bags offline (``alfred_player --record`` / ``alfred_sim --record``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hapfi_ros.commands.common import print_json_last
from hapfi_ros.errors import InvalidInput


def register(subparsers: argparse._SubParsersAction) -> None:
    score = subparsers.add_parser(
        "score", help="score recorded plan bags (Table 1 metric, recovery steps included; task outcomes of "
                      "closed-loop recordings)",
        description="Replay recordings (alfred_player) are scored step by step against the expert's sub-goals; "
                    "closed-loop recordings (alfred_sim) have no expert step to compare with: their episodes' "
                    "alfred/outcome give the task success table of hapfi rollout (under \"closed_loop\" in --json).")
    score.add_argument("bags", nargs="+", metavar="BAG",
                       help="plan bag folders written by alfred_player --record or alfred_sim --record")
    score.add_argument("--name", default="hapfi_planner", help="row name in the table (default hapfi_planner)")
    score.add_argument("--json", action="store_true", help="also print one JSON object as the last line")
    score.set_defaults(func=run_score)


def run_score(args: argparse.Namespace) -> int:
    from hapfi_ros.evaluation.metrics import format_table, step_kind_table
    from hapfi_ros.evaluation.outcomes import format_summary, summarize
    from hapfi_ros.evaluation.recording import read_plan_bags

    pairer = read_plan_bags([Path(bag) for bag in args.bags])
    records = pairer.records()
    if not records and not pairer.outcomes:
        raise InvalidInput(f"no step of {', '.join(args.bags)} has both a hapfi/subgoal and its "
                           "alfred/expert_subgoal, and no episode has an alfred/outcome; record plan bags with "
                           "`alfred_player --record OUT` or `alfred_sim --record OUT`")
    result: dict = {"planner": args.name, "bags": len(args.bags)}
    if records:
        summary = pairer.scorer().summary("recorded")
        summary.update(unanswered_steps=pairer.unanswered_steps, unpaired_plans=pairer.unpaired_plans,
                       duplicate_plans=pairer.duplicate_plans)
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
        result.update(summary)
    if pairer.outcomes:
        closed_loop = summarize(pairer.outcomes)
        print(f"{args.name} closed loop in {len(args.bags)} recorded bag(s): {closed_loop['episodes']} episodes, "
              "task outcomes")
        print(format_summary(args.name, closed_loop))
        result["closed_loop"] = closed_loop
    if args.json:
        print_json_last(result)
    return 0
