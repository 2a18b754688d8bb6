"""``hapfi evaluate``: score a planner on an ALFRED split with the shared metric (teacher forcing)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from typing import TYPE_CHECKING

from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.cameras import CameraSpec, add_camera_arg
from hapfi_ros.commands.common import add_navigate_arg, print_json_last
from hapfi_ros.errors import InvalidInput
from hapfi_ros.paths import DEFAULT_MODEL, find_shipped_model, find_shipped_path
from hapfi_ros.training.baselines import ALIGNMENTS, TEMPLATE_PLANNERS, make_template_planner
from hapfi_ros.vocab import NAVIGATE_TARGETS

if TYPE_CHECKING:
    from hapfi_ros.evaluation.metrics import Scorer, TeacherForcedPlanner
    from hapfi_ros.training.dataset import StepSequence

#: Bags scored in one batched forward by ``evaluate --bags``.
EPISODES_PER_FORWARD = 16
#: ``--ablate``: another episode's camera images and detections ("frames"), or its images alone ("images").
ABLATIONS = ("frames", "images")
TEMPLATE_NOTE = ("note: template planners navigate to the next interaction's target (the 'object' convention); "
                 "under 'location' they cannot know where things lie, so their Navigate steps mostly miss.")


def register(subparsers: argparse._SubParsersAction) -> None:
    evaluate = subparsers.add_parser(
        "evaluate", help="score a planner on an ALFRED split or on episode bags (Table 1 metric)",
        description="Per-step teacher-forced accuracy of action, object, receptacle and all three (Total), "
                    "whole-plan exact match, per task type and per step kind. A HAPFI checkpoint is scored on "
                    "ALFRED json (language row) or on episode bags (any row; visual rows need frames).")
    which = evaluate.add_mutually_exclusive_group()
    which.add_argument("--checkpoint", help="HAPFI checkpoint: a folder or a shipped name (hapfi-lang, "
                                            f"models/hapfi-lang, ...; default {DEFAULT_MODEL})")
    which.add_argument("--planner", choices=TEMPLATE_PLANNERS,
                       help="film: FILM's templates fed the instruction classifier's predictions; "
                            "oracle-template: the templates fed ALFRED's ground-truth arguments")
    source = evaluate.add_mutually_exclusive_group(required=True)
    source.add_argument("--alfred-dir",
                        help="a json_2.1.0 folder (holding the split folders) or an ALFRED .tar.xz file")
    source.add_argument("--bags", metavar="FOLDER", help="episode bags (hapfi synth / convert) to score on")
    evaluate.add_argument("--split", default="valid_seen", help="split to read with --alfred-dir (default valid_seen)")
    add_navigate_arg(evaluate, default=None,
                     default_help="a checkpoint's own convention; location for the template planners")
    evaluate.add_argument("--history-length", type=int, help="l for a HAPFI checkpoint (default: its own)")
    evaluate.add_argument("--device", default="cpu", help="torch device for a checkpoint (default cpu)")
    evaluate.add_argument("--classifier", help="instruction classifier for --planner film: a folder or a shipped "
                                               "name (default: the shipped film-classifier)")
    evaluate.add_argument("--alignment", choices=ALIGNMENTS,
                          help="template planners: history (default) gives step n the true history S_<n and "
                               "predicts the template's next sub-goal from where that history stands, as HAPFI is "
                               "scored; index compares step n with the plan's n-th sub-goal, so one deviation "
                               "shifts every later step")
    evaluate.add_argument("--limit", type=int, help="score only the first N episodes (or bags)")
    evaluate.add_argument("--ablate", choices=ABLATIONS,
                          help="frames: every bag's frames and detections are taken from the next bag; images: "
                               "only its camera images, the detections staying its own (a camera that sees "
                               "another scene than the detector reports); the instruction, sub-goal history "
                               "and labels stay. To measure what a row reads from what it sees")
    add_camera_arg(evaluate)
    evaluate.add_argument("--json", action="store_true", help="also print one JSON object as the last line")
    evaluate.add_argument("--plot", metavar="OUT.png",
                          help="write a PNG of the action confusion matrix and the errors per step kind")
    evaluate.set_defaults(func=run_evaluate)


def make_teacher_forced_planner(args: argparse.Namespace) -> tuple[TeacherForcedPlanner, dict]:
    """The planner the arguments ask for, and what identifies it in the results."""
    if args.classifier and args.planner != "film":
        raise InvalidInput("--classifier applies to --planner film only")
    if args.alignment and not args.planner:
        raise InvalidInput("--alignment applies to the template planners (--planner) only")
    if not args.planner:
        args.checkpoint = args.checkpoint or DEFAULT_MODEL
        folder = find_shipped_model(args.checkpoint)  # before torch loads: a wrong name fails at once
        from hapfi_ros.training.prediction import TeacherForcedCheckpoint

        planner = TeacherForcedCheckpoint(str(folder), args.device, args.history_length)
        convention = planner.config.navigate_target
        if args.navigate_target not in (None, convention):
            raise InvalidInput(f"{args.checkpoint} learned the {convention!r} Navigate convention; "
                               f"drop --navigate-target or pass {convention!r}")
        args.navigate_target = convention
        if args.alfred_dir and planner.config.uses_vision:
            raise InvalidInput(f"row {planner.config.row!r} needs camera frames, which ALFRED json lacks: "
                               "score it on episode bags (--bags FOLDER, made by hapfi synth or hapfi convert)")
        return planner, {"checkpoint": args.checkpoint, "row": planner.config.row}
    if args.bags:
        raise InvalidInput("template planners need ALFRED json (--alfred-dir); episode bags take --checkpoint")
    args.navigate_target = args.navigate_target or NAVIGATE_TARGETS[0]
    alignment = args.alignment or ALIGNMENTS[0]
    classifier = find_shipped_model(args.classifier) if args.classifier else None
    planner = make_template_planner(args.planner, classifier, alignment)
    identity: dict = {"planner": args.planner, "alignment": alignment}
    if args.planner == "film":
        identity["classifier"] = str(planner.classifier_folder)
    return planner, identity


def swap_frames(sequences: list[StepSequence], ablate: str = "frames") -> list[StepSequence]:
    """The ``ablate`` ablation (``ABLATIONS``): episode i gets the images (and with "frames" the detections) of
    episode i + 1 (the last gets the first's), cut to its length or padded with that episode's last frame;
    text and labels stay its own."""
    if len(sequences) < 2:
        raise InvalidInput(f"--ablate {ablate} needs at least two episodes to swap frames between")
    swapped = []
    for index, sequence in enumerate(sequences):
        donor = sequences[(index + 1) % len(sequences)]
        picks = [min(step, len(donor.images) - 1) for step in range(len(sequence.subgoals))]
        detections = [donor.detections[k] for k in picks] if ablate == "frames" else sequence.detections
        swapped.append(replace(sequence, images=[donor.images[k] for k in picks], detections=detections))
    return swapped


def evaluate_bags(planner, folder: str, limit: int | None, ablate: str | None = None,
                  camera: CameraSpec | None = None) -> tuple[Scorer, str]:
    """Score a checkpoint on episode bags (a folder or a shipped name; recovery steps included); returns the
    scorer and the bags' convention."""
    from tqdm import tqdm

    from hapfi_ros.alfred.bags import find_episode_bags, read_episode_bag
    from hapfi_ros.alfred.render import RENDER_VERSION
    from hapfi_ros.alfred.synth import through_camera
    from hapfi_ros.evaluation.metrics import Scorer
    from hapfi_ros.training.dataset import from_synthetic

    scorer, conventions, versions, sequences = Scorer(), set(), set(), []
    for path in tqdm(find_episode_bags(find_shipped_path("bags", folder))[:limit], desc="read bags", unit="episode"):
        episode = read_episode_bag(path) if camera is None else through_camera(read_episode_bag(path), camera)
        conventions.add(episode.metadata.get("navigate_target", NAVIGATE_TARGETS[0]))
        versions.add(episode.metadata.get("render_version"))
        sequences.append(from_synthetic(episode))
    if len(conventions) > 1:
        raise InvalidInput(f"{folder} mixes Navigate conventions {sorted(conventions)}")
    stale = sorted(str(version) for version in versions if version not in (None, RENDER_VERSION))
    if stale:
        print(f"warning: {folder} holds renders of version {', '.join(stale)}, this renderer is version "
              f"{RENDER_VERSION}; render them again with hapfi synth", file=sys.stderr)
    if ablate:
        sequences = swap_frames(sequences, ablate)
    with tqdm(total=len(sequences), desc="evaluate", unit="episode") as bar:
        for start in range(0, len(sequences), EPISODES_PER_FORWARD):
            chunk = sequences[start:start + EPISODES_PER_FORWARD]
            for sequence, predicted in zip(chunk, planner.predict_sequences(chunk), strict=True):
                scorer.add_episode(sequence.episode_id, sequence.task_type, predicted, sequence.subgoals,
                                   sequence.recovery)
            bar.update(len(chunk))
    return scorer, conventions.pop() if conventions else NAVIGATE_TARGETS[0]


def run_evaluate(args: argparse.Namespace) -> int:
    from hapfi_ros.evaluation.metrics import evaluate_planner, format_table, step_kind_table

    if args.limit is not None and args.limit < 1:
        raise InvalidInput(f"--limit must be at least 1, got {args.limit}")
    if args.ablate and not args.bags:
        raise InvalidInput(f"--ablate {args.ablate} needs episode bags (--bags FOLDER) and a checkpoint")
    if not args.camera.is_identity and not args.bags:
        raise InvalidInput("--camera changes frames, which ALFRED json lacks: give episode bags (--bags FOLDER)")
    planner, identity = make_teacher_forced_planner(args)
    if args.ablate:
        identity["ablate"] = args.ablate
    if args.bags:
        scorer, convention = evaluate_bags(planner, args.bags, args.limit, args.ablate, args.camera)
        identity["camera"] = args.camera.name
        if convention != args.navigate_target:
            raise InvalidInput(f"the bags use the {convention!r} Navigate convention, the checkpoint "
                               f"{args.navigate_target!r}")
        split = f"bags:{args.bags}"
    else:
        episodes = load_episodes(args.alfred_dir, args.split, args.navigate_target)
        if not episodes:
            raise InvalidInput(f"no episodes with a plan in split {args.split!r} of {args.alfred_dir}")
        scorer = evaluate_planner(planner, episodes[:args.limit])
        split = args.split
    summary = scorer.summary(split)
    name = identity["checkpoint"] if args.checkpoint else f"{identity['planner']} ({identity['alignment']}-aligned)"
    print(f"{name} on {split} ({summary['episodes']} episodes, {summary['steps']} steps), "
          f"navigate target: {args.navigate_target}")
    print(format_table([(name, summary)]))
    if args.planner:
        print(TEMPLATE_NOTE)
    print("\nper task type:")
    print(format_table(sorted(summary["per_task_type"].items()), title="task type"))
    print("\nper step kind:")
    print(step_kind_table(summary))
    print("\nmost frequent confusions (expert -> predicted: steps):")
    for field, confusions in summary["top_confusions"].items():
        print(f"  {field:<11} " + ("; ".join(f"{expert} -> {predicted}: {steps}"
                                             for expert, predicted, steps in confusions) or "none"))
    if args.plot:
        scorer.confusion_plot(args.plot)
        print(f"plot written to {args.plot}")
    if args.json:
        print_json_last({**summary, **identity, "navigate_target": args.navigate_target})
    return 0
