"""``hapfi rollout``: planners run closed loop through simulated ALFRED episodes, scored by task success."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from pathlib import Path
from typing import TextIO

from hapfi_ros.alfred.trajectories import load_episodes, spread_over_task_types
from hapfi_ros.cameras import add_camera_arg, add_scene_style_arg
from hapfi_ros.closed_loop import BATCH_EPISODES, CLOSED_LOOP_PLANNERS
from hapfi_ros.commands.common import add_alfred_args, add_navigate_arg, print_json_last
from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.engines import ENGINES
from hapfi_ros.paths import DEFAULT_MODEL, find_shipped_model
from hapfi_ros.training.holdout import HOLDOUT_FRACTION, in_holdout


def register(subparsers: argparse._SubParsersAction) -> None:
    command = subparsers.add_parser(
        "rollout", help="run a planner closed loop through simulated ALFRED episodes (task success)",
        description="Each episode is executed in the simulated world of hapfi synth (the same seed gives the same "
                    "rooms, frames and injected failures to every planner): the planner's sub-goals are executed "
                    "with ALFRED's preconditions, it sees what follows, and the task succeeds when every goal "
                    "condition of ALFRED's own goal holds at Stop (within twice the expert plan plus 5 steps).")
    which = command.add_mutually_exclusive_group()
    which.add_argument("--checkpoint", help="HAPFI checkpoint run closed loop: a folder or a shipped name "
                                            f"(hapfi-lang, models/hapfi-lang, ...; default {DEFAULT_MODEL})")
    which.add_argument("--planner", choices=CLOSED_LOOP_PLANNERS,
                       help="film / oracle-template: FILM's template plan of the classifier's / the true task "
                            "arguments, executed without re-planning; expert: ALFRED's plan replayed open loop")
    add_alfred_args(command)
    command.add_argument("--failure-rate", type=float, default=0.0,
                         help="share of episodes with injected failures, as for hapfi synth (default 0)")
    command.add_argument("--seed", type=int, default=0, help="world, frame and failure seed (default 0)")
    command.add_argument("--limit", type=int, help="only N episodes, spread over the seven task types")
    command.add_argument("--train-holdout", type=float, nargs="?", const=HOLDOUT_FRACTION, metavar="FRACTION",
                         help="with --split train: only the trajectories that hapfi train holds out for "
                              f"selection (its --holdout, default {HOLDOUT_FRACTION}), to compare checkpoints "
                              "closed loop without valid_seen")
    command.add_argument("--size", type=int, default=300, help="frame width and height in pixels (default 300)")
    command.add_argument("--scene-objects", help="scene_objects.json (default: the one beside the ALFRED data)")
    add_scene_style_arg(command)
    add_camera_arg(command)
    add_navigate_arg(command, default_help="location; the Navigate convention of the expert plan replayed")
    command.add_argument("--world", metavar="scene|plan",
                         help="scene: each episode's own ALFRED room; plan: hapfi synth's world inferred from the plan "
                              "(default: scene where the episode carries its scene)")
    command.add_argument("--classifier", help="instruction classifier for --planner film: a folder or a shipped "
                                              "name (default: the shipped film-classifier)")
    command.add_argument("--device", default="cpu", help="torch device for a checkpoint (default cpu)")
    command.add_argument("--history-length", type=int, help="l for a HAPFI checkpoint (default: its own)")
    command.add_argument("--engine", choices=ENGINES, default="torch",
                         help="what runs a checkpoint's step: torch, or onnxruntime (CPU; the checkpoint's model.onnx "
                              "from hapfi export; logits within 1e-4 of torch's) (default torch)")
    command.add_argument("--batch-episodes", type=int, default=BATCH_EPISODES,
                         help=f"episodes run side by side, one forward per step (default {BATCH_EPISODES})")
    command.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                         help="processes sharing the batches out, one torch thread each; the results and traces "
                              "are those of one process (default: one per CPU core, here %(default)s)")
    command.add_argument("--json", action="store_true", help="also print one JSON object as the last line")
    command.add_argument("--trace", type=Path, metavar="FILE",
                         help="write every episode's closed loop to FILE, one JSON object per line: instruction, "
                              "expert plan, each step (place and held object before it, the sub-goal, success, "
                              "the refusal's reason, the failure injected) and the outcome")
    command.set_defaults(func=run_rollout)


def run_rollout(args: argparse.Namespace) -> int:
    from hapfi_ros.alfred.scene_world import WORLDS
    from hapfi_ros.alfred.synth import Appearance, load_scene_objects
    from hapfi_ros.closed_loop import make_closed_loop_planner, rollout
    from hapfi_ros.evaluation.outcomes import format_summary, summarize

    if args.limit is not None and args.limit < 1:
        raise InvalidInput(f"--limit must be at least 1, got {args.limit}")
    if args.train_holdout is not None and args.split != "train":
        raise InvalidInput(f"--train-holdout selects train trajectories: give --split train (not {args.split!r})")
    if args.train_holdout is not None and not 0 < args.train_holdout < 1:
        raise InvalidInput(f"--train-holdout takes a fraction between 0 and 1, got {args.train_holdout}")
    if args.world is not None and args.world not in WORLDS:
        raise InvalidInput(f"unknown world {args.world!r}; expected one of {', '.join(WORLDS)}")
    if args.classifier and args.planner != "film":
        raise InvalidInput("--classifier applies to --planner film only")
    if args.navigate_target != "location" and args.planner != "expert":
        raise InvalidInput("--navigate-target applies to --planner expert only (a checkpoint plans in its own "
                           "convention, the templates navigate to each interaction's target)")
    scene_objects = load_scene_objects(args.scene_objects, args.alfred_dir)
    if not args.planner:
        args.checkpoint = args.checkpoint or DEFAULT_MODEL
    checkpoint = str(find_shipped_model(args.checkpoint)) if args.checkpoint else None
    classifier = str(find_shipped_model(args.classifier)) if args.classifier else None
    if checkpoint:
        import torch

        torch.set_num_threads(1)  # one thread a process: two on 2 shared cores are several times slower
    if args.engine != "torch" and not checkpoint:
        raise InvalidInput("--engine applies to a HAPFI checkpoint only")
    planner = make_closed_loop_planner(checkpoint, args.planner, classifier, args.device, args.history_length,
                                       args.engine)
    episodes = load_episodes(args.alfred_dir, args.split, args.navigate_target)
    if args.train_holdout is not None:
        episodes = [episode for episode in episodes if in_holdout(episode.episode_id, args.train_holdout)]
    episodes = spread_over_task_types(episodes, args.limit)
    if not episodes:
        raise InvalidInput(f"no episodes with a plan in split {args.split!r} of {args.alfred_dir}")
    with open_trace(args.trace) as trace:
        outcomes = rollout(episodes, planner, args.seed, args.failure_rate, scene_objects, args.size,
                           args.batch_episodes, appearance=Appearance(args.camera, args.scene_style),
                           finished=None if trace is None else lambda episode: print(json.dumps(episode), file=trace),
                           workers=args.workers, world=args.world)
    summary = summarize(outcomes)
    identity = {"checkpoint": args.checkpoint} if args.checkpoint else {"planner": args.planner}
    if args.checkpoint:
        identity["row"] = planner.config.row
        identity["engine"] = args.engine
    if args.planner == "expert":
        identity["navigate_target"] = args.navigate_target
    name = args.checkpoint or planner.name  # a checkpoint as given (hapfi-full), not its resolved folder
    print(f"{name} on {args.split}: {summary['episodes']} episodes closed loop, failure rate "
          f"{args.failure_rate}, seed {args.seed}")
    print(format_summary(name, summary))
    if args.json:
        print_json_last({**summary, **identity, "split": args.split, "failure_rate": args.failure_rate,
                         "seed": args.seed, "size": args.size, "camera": args.camera.name, "world": args.world,
                         "scene_style": args.scene_style,
                         **({"train_holdout": args.train_holdout} if args.train_holdout is not None else {})})
    return 0


def open_trace(path: Path | None) -> contextlib.AbstractContextManager[TextIO | None]:
    """The trace file opened for writing (its folder made), or nothing without ``--trace``."""
    if path is None:
        return contextlib.nullcontext()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return path.open("w", encoding="utf-8")
    except OSError as error:
        raise InvalidInput(f"cannot write the trace {path}: {error.strerror}") from None
