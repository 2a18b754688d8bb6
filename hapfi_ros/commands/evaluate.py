"""``hapfi evaluate``: score a planner on an ALFRED split with the shared metric (teacher forcing)."""

from __future__ import annotations

import argparse

from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.commands.common import add_alfred_args, add_navigate_arg, print_json_last
from hapfi_ros.subgoal import InvalidInput
from hapfi_ros.training.baselines import PLANNERS, make_template_planner
from hapfi_ros.training.metrics import STEP_KINDS, EpisodePlanner, evaluate_planner, format_table

TEMPLATE_NOTE = ("note: template planners navigate to the next interaction's target (the 'object' convention); "
                 "under 'location' they cannot know where things lie, so their Navigate steps mostly miss.")


def register(subparsers: argparse._SubParsersAction) -> None:
    evaluate = subparsers.add_parser("evaluate", help="score a planner on an ALFRED split (Table 1 metric)")
    evaluate.add_argument("--planner", choices=PLANNERS, required=True,
                          help="film: FILM's templates fed the instruction classifier's predictions; "
                               "oracle-template: the templates fed ALFRED's ground-truth arguments")
    add_alfred_args(evaluate)
    add_navigate_arg(evaluate)
    evaluate.add_argument("--classifier", help="instruction classifier folder for --planner film "
                                               "(default: the shipped models/film-classifier)")
    evaluate.add_argument("--limit", type=int, help="score only the first N episodes")
    evaluate.add_argument("--json", action="store_true", help="also print one JSON object as the last line")
    evaluate.add_argument("--plot", metavar="OUT.png",
                          help="write a PNG of the action confusion matrix and the errors per step kind")
    evaluate.set_defaults(func=run_evaluate)


def make_planner(args: argparse.Namespace) -> tuple[EpisodePlanner, dict]:
    """The planner the arguments ask for, and what identifies it in the results."""
    if args.classifier and args.planner != "film":
        raise InvalidInput("--classifier applies to --planner film only")
    planner = make_template_planner(args.planner, args.classifier)
    identity: dict = {"planner": args.planner}
    if args.planner == "film":
        identity["classifier"] = str(planner.classifier_folder)
    return planner, identity


def step_kind_table(summary: dict) -> str:
    lines = [f"{'step kind':<16} | {'steps':>6} | {'errors':>6} | {'Total':>6}"]
    lines.append("-" * len(lines[0]))
    for kind in STEP_KINDS:
        row = summary["per_step_kind"][kind]
        lines.append(f"{kind:<16} | {row['steps']:>6} | {row['errors']:>6} | {row['total']:>6.2f}")
    return "\n".join(lines)


def run_evaluate(args: argparse.Namespace) -> int:
    if args.limit is not None and args.limit < 1:
        raise InvalidInput(f"--limit must be at least 1, got {args.limit}")
    planner, identity = make_planner(args)
    episodes = load_episodes(args.alfred_dir, args.split, args.navigate_target)
    if not episodes:
        raise InvalidInput(f"no episodes with a plan in split {args.split!r} of {args.alfred_dir}")
    episodes = episodes[:args.limit]
    scorer = evaluate_planner(planner, episodes)
    summary = scorer.summary(args.split)
    name = identity["planner"]
    print(f"{name} on {args.split} ({summary['episodes']} episodes, {summary['steps']} steps), "
          f"navigate target: {args.navigate_target}")
    print(format_table([(name, summary)]))
    if args.planner in PLANNERS:
        print(TEMPLATE_NOTE)
    print("\nper task type:")
    print(format_table(sorted(summary["per_task_type"].items()), title="task type"))
    print("\nper step kind:")
    print(step_kind_table(summary))
    if args.plot:
        scorer.confusion_plot(args.plot)
        print(f"plot written to {args.plot}")
    if args.json:
        print_json_last({**summary, **identity, "navigate_target": args.navigate_target})
    return 0
