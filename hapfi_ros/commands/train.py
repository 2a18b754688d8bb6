"""``hapfi train``: train one Table 1 row of HAPFI on ALFRED train (``torchrun`` for several processes)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hapfi_ros.cameras import (
    CAMERA_HELP,
    DEFAULT_CAMERA,
    DEFAULT_SCENE_STYLE,
    HELDOUT_CAMERAS,
    TRAINING_SCENE_STYLES,
    camera_argument,
)
from hapfi_ros.commands.common import add_alfred_args, add_navigate_arg
from hapfi_ros.model.config import INSTRUCTIONS, ROWS, STEPS_INSTRUCTION_TOKENS
from hapfi_ros.paths import find_shipped_model
from hapfi_ros.training.holdout import HOLDOUT_FRACTION


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train", help="train a HAPFI row on ALFRED train (validation on a train hold-out)",
        description="Train HAPFI on ALFRED train with teacher forcing. Validation after each epoch runs on a "
                    "held-out slice of train trajectories (never valid_seen); the checkpoint with the best "
                    "selection score is kept in --out with train_log.jsonl and training.png. The selection score "
                    "is the hold-out Total, plus half the recovery-step Total where the hold-out is rendered "
                    "with failures; for rows that read RGB, the mean of that score on plain frames and through "
                    "--selection-camera. Visual rows train on synthetic episodes rendered on the fly; with a frozen "
                    "RGB encoder (overrides freeze_rgb) each episode is rendered once and its frame inputs are "
                    "cached. Several processes: torchrun --nproc-per-node N -m hapfi_ros.cli train ...")
    add_alfred_args(parser, split=None)
    parser.add_argument("--row", choices=ROWS, default="lang",
                        help="Table 1 row (default lang); boxes: the detector-only row (B_n, B_<n, S_<n, I), no RGB")
    parser.add_argument("--preset", choices=("small", "paper"), default="small", help="model size (default small)")
    parser.add_argument("--instructions", choices=INSTRUCTIONS, default="goal",
                        help="the instruction the row reads: goal (ALFRED's task_desc, default) or goal+steps (also "
                             "its step-by-step high_descs, FILM's other setting; max_instruction_tokens "
                             f"{STEPS_INSTRUCTION_TOKENS} unless --overrides says)")
    parser.add_argument("--out", required=True, help="checkpoint folder to write, e.g. models/hapfi-lang")
    add_navigate_arg(parser)
    parser.add_argument("--epochs", type=int, default=3, help="epochs (default 3)")
    parser.add_argument("--batch-size", type=int, default=256,
                        help="steps per global batch; whole episodes stay together (default 256)")
    parser.add_argument("--lr", type=float, default=5e-4, help="peak learning rate (default 5e-4)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--resume", action="store_true", help="continue from the last finished epoch in --out")
    parser.add_argument("--save-epochs", action="store_true",
                        help="also keep every epoch's checkpoint, kept or not, in OUT.epochs/epoch-N "
                             "(e.g. to start another run from an epoch that was not the best)")
    parser.add_argument("--limit", type=int, default=0,
                        help="use N train episodes drawn at random with the seed (default all)")
    parser.add_argument("--synthetic", action="store_true",
                        help="language row: train on rendered episodes with failures, as the visual rows do")
    parser.add_argument("--holdout", type=float, default=HOLDOUT_FRACTION,
                        help=f"fraction of train trajectories held out (default {HOLDOUT_FRACTION})")
    parser.add_argument("--failure-rate", type=float, default=0.3,
                        help="probability that a rendered episode gets injected failures (visual rows and "
                             "--synthetic; default 0.3)")
    parser.add_argument("--holdout-failure-rate", type=float, default=0.5,
                        help="share of the rendered hold-out's episodes with failures (default 0.5)")
    parser.add_argument("--recovery-weight", type=float, default=1.0,
                        help="loss weight of recovery steps, the others weighing 1 (default 1)")
    parser.add_argument("--vision-lr", type=float, default=0.0,
                        help="peak learning rate of everything --init-from did not start: vision side, fusion, "
                             "heads (default: --lr)")
    parser.add_argument("--bf16", action="store_true",
                        help="forward passes in bfloat16 autocast (weights and updates stay float32): faster "
                             "on CPUs with AMX and on GPUs; ignored, with a warning, on a CPU without native "
                             "bfloat16 (AVX2 only), where it would be 5x or more slower")
    parser.add_argument("--init-from", default="", metavar="CHECKPOINT",
                        help="start from this checkpoint's tokenizer and language side (a folder or a shipped "
                             "name, e.g. a visual row from hapfi-lang); matching tensors are copied")
    parser.add_argument("--closed-loop-from", default="", metavar="CHECKPOINT",
                        help="DAgger: roll this checkpoint (a folder or a shipped name) out closed loop on train "
                             "episodes before the first epoch and train on the states it reaches too, each labelled "
                             "with the correct next sub-goal (an oracle from the world and the expert plan), its own "
                             "sub-goals as history")
    parser.add_argument("--closed-loop-episodes", type=int, default=0, metavar="N",
                        help="train episodes (never hold-out ones) drawn with the seed for --closed-loop-from "
                             "(default 0: none)")
    parser.add_argument("--closed-loop-failure-rate", type=float, default=0.5,
                        help="share of the closed-loop episodes with injected failures (default 0.5)")
    parser.add_argument("--frame-dropout", type=float, default=0.0, metavar="SHARE",
                        help="modality dropout for rows that read RGB: in this share of the training sequences of "
                             "each epoch (drawn with the seed) every RGB frame is replaced, in equal thirds, by a "
                             "black frame, another training sequence's frame, or uniform noise; labels, history and "
                             "boxes stay (default 0: none)")
    parser.add_argument("--selection-camera", default="randomised", metavar="NAME|MODULE:FUNCTION",
                        help="rows that read RGB: the hold-out is also scored through this camera (a built-in or "
                             "module:function, as --camera elsewhere; never the held-out family "
                             f"{', '.join(HELDOUT_CAMERAS)}) and selection takes the mean of both scores; none: "
                             "plain frames only (default randomised)")
    add_training_style_arg(parser, "the training episodes, the hold-out and the closed-loop states")
    parser.add_argument("--camera", type=camera_argument, default=DEFAULT_CAMERA, metavar="NAME|MODULE:FUNCTION",
                        help="the camera of the training, hold-out and closed-loop frames (never the held-out "
                             f"family {', '.join(HELDOUT_CAMERAS)}): {CAMERA_HELP}")
    parser.add_argument("--frame-cache-dir", default="", metavar="DIR",
                        help="visual rows with a frozen RGB encoder: keep the cached frame inputs (E^O, box masks; "
                             "about 62 KB per step at 112 px) in memory-mapped files in DIR, paged in and out by "
                             "the kernel, instead of in memory: an epoch over all of ALFRED train caches about "
                             "17 GB. The files are unlinked as they are made: DIR holds nothing once the run ends "
                             "(default: in memory)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--overrides", default="", help="JSON object of model config overrides")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)
    register_pretrain(subparsers)
    register_average(subparsers)
    register_frame_check(subparsers)


def add_training_style_arg(parser: argparse.ArgumentParser, rendered: str) -> None:
    """``--scene-style`` of the training commands: a renderer style or mixed."""
    parser.add_argument("--scene-style", choices=TRAINING_SCENE_STYLES, default=DEFAULT_SCENE_STYLE,
                        help=f"how {rendered} are drawn: plain (what the shipped checkpoints were trained on), "
                             "randomised (domain randomisation per episode: class colours and textures, walls, floors, "
                             "clutter, light and camera drawn anew; boxes, detections and labels as plain) or mixed "
                             f"(half of the episodes, drawn with the seed, randomised); default {DEFAULT_SCENE_STYLE}")


def register_pretrain(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "pretrain-vit", help="pretrain the RGB ViT on rendered frames of ALFRED train (labels from the renderer)",
        description="Pretrain HAPFI's RGB ViT on rendered frames of ALFRED train trajectories (never valid_seen), "
                    "grounding-style: the class at each patch, the classes in view, the receptacle in front, "
                    "the held object, open/on states. Writes a ViT folder (config.json, model.safetensors) for "
                    "--overrides '{\"pretrained_vit\": \"DIR\"}' of hapfi train, with each label's accuracy on "
                    "held-out train frames, rendered plain and randomised, after every epoch (labels.json, "
                    "pretrain_log.jsonl).")
    add_alfred_args(parser, split=None)
    parser.add_argument("--out", required=True, help="folder to write, e.g. models/vit-synth")
    parser.add_argument("--episodes", type=int, default=5000, help="train annotations to render (default 5000)")
    parser.add_argument("--holdout-episodes", type=int, default=300,
                        help="hold-out annotations to render for the accuracies (default 300)")
    parser.add_argument("--epochs", type=int, default=3, help="epochs (default 3)")
    parser.add_argument("--batch-size", type=int, default=128, help="frames per batch (default 128)")
    parser.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (default 1e-3)")
    parser.add_argument("--failure-rate", type=float, default=0.5,
                        help="share of rendered episodes with injected failures (default 0.5)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    add_training_style_arg(parser, "the training frames")
    parser.add_argument("--augment", action="store_true",
                        help="photometric augmentation per frame and epoch (80 %% of the frames): white balance, "
                             "gamma, saturation or monochrome, contrast, brightness, blur, sensor noise")
    parser.add_argument("--compare", nargs="+", default=[], metavar="VIT_DIR",
                        help="after pretraining, score these ViT folders (e.g. models/vit-synth) and the new one "
                             "alike: each frozen, fresh heads trained --probe-epochs on the same training frames "
                             "(no augmentation), scored on the same plain and randomised hold-out (labels.json "
                             "comparison)")
    parser.add_argument("--probe-epochs", type=int, default=1, help="epochs of each --compare probe (default 1)")
    parser.add_argument("--overrides", default="", help="JSON object of model config overrides (ViT sizes)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_pretrain)


def run_pretrain(args: argparse.Namespace) -> int:
    from hapfi_ros.training.pretrain_vit import PretrainOptions, pretrain_vit

    summary = pretrain_vit(PretrainOptions(
        alfred_dir=args.alfred_dir, out=args.out, episodes=args.episodes, holdout_episodes=args.holdout_episodes,
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, failure_rate=args.failure_rate,
        seed=args.seed, overrides=args.overrides, scene_style=args.scene_style, augment=args.augment,
        compare=tuple(args.compare), probe_epochs=args.probe_epochs, progress=not args.no_progress))
    for key in ("holdout", "holdout_randomised"):
        print(f"pretrained ViT in {args.out}: {key.replace('_', ' ')} " + ", ".join(
            f"{name} {value:.1f} %" for name, value in summary[key].items()))
    return 0


def run(args: argparse.Namespace) -> int:
    init_from, closed_loop_from = (str(find_shipped_model(spec)) if spec else ""
                                   for spec in (args.init_from, args.closed_loop_from))
    from hapfi_ros.training.trainer import TrainOptions, train

    result = train(TrainOptions(
        alfred_dir=args.alfred_dir, out=args.out, row=args.row, preset=args.preset, instructions=args.instructions,
        navigate_target=args.navigate_target, epochs=args.epochs, batch_steps=args.batch_size, lr=args.lr,
        seed=args.seed, resume=args.resume, holdout_fraction=args.holdout, limit=args.limit,
        failure_rate=args.failure_rate, synthetic=args.synthetic, init_from=init_from, device=args.device,
        overrides=args.overrides, holdout_failure_rate=args.holdout_failure_rate,
        recovery_weight=args.recovery_weight, vision_lr=args.vision_lr, bf16=args.bf16,
        closed_loop_from=closed_loop_from, closed_loop_episodes=args.closed_loop_episodes,
        closed_loop_failure_rate=args.closed_loop_failure_rate, save_epochs=args.save_epochs,
        frame_dropout=args.frame_dropout, selection_camera=args.selection_camera, scene_style=args.scene_style,
        camera=args.camera.name, frame_cache_dir=args.frame_cache_dir, progress=not args.no_progress))
    print(f"best hold-out selection score {result['best_holdout_selection']:.2f}, checkpoint in {result['out']}")
    return 0


def register_average(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "average", help="average the weights of checkpoints of one model (a model soup)",
        description="Write the weighted mean of the weights of two or more checkpoints of one model (same "
                    "config and tokenizer, e.g. runs fine-tuned from one start). With --alfred-dir, score the "
                    "average and each input on the train hold-out of a hapfi train run (same --limit, --seed, "
                    "--holdout, --holdout-failure-rate), so that it is kept only where it beats them there.")
    parser.add_argument("checkpoints", nargs="+", metavar="CHECKPOINT",
                        help="checkpoints to average (folders or shipped names)")
    parser.add_argument("--out", required=True, help="checkpoint folder to write")
    parser.add_argument("--weights", type=float, nargs="+", default=None,
                        help="one weight per checkpoint, summing to 1 (default equal)")
    parser.add_argument("--alfred-dir", default="",
                        help="ALFRED json folder or .tar.xz: also score on the train hold-out of a run")
    parser.add_argument("--limit", type=int, default=0, help="the run's --limit (default all)")
    parser.add_argument("--seed", type=int, default=0, help="the run's --seed (default 0)")
    parser.add_argument("--holdout", type=float, default=HOLDOUT_FRACTION,
                        help=f"the run's --holdout (default {HOLDOUT_FRACTION})")
    parser.add_argument("--holdout-failure-rate", type=float, default=0.5,
                        help="the run's --holdout-failure-rate (default 0.5)")
    parser.add_argument("--synthetic", action="store_true", help="the run's --synthetic (language rows)")
    parser.add_argument("--selection-camera", default="randomised", metavar="NAME|MODULE:FUNCTION",
                        help="the run's --selection-camera (rows that read RGB; default randomised)")
    add_training_style_arg(parser, "the hold-out's episodes (as in the run: give its --scene-style)")
    parser.set_defaults(func=run_average)


def run_average(args: argparse.Namespace) -> int:
    folders = [find_shipped_model(spec) for spec in args.checkpoints]
    from hapfi_ros.model.checkpoint import average_checkpoints, save_checkpoint
    from hapfi_ros.training.trainer import run_episodes, score_replaced

    model, tokenizer, metadata = average_checkpoints(folders, args.weights)
    save_checkpoint(args.out, model, tokenizer, metadata)
    print(f"average of {', '.join(args.checkpoints)} in {args.out}")
    if not args.alfred_dir:
        return 0
    _, holdout = run_episodes(args.alfred_dir, model.config.navigate_target, args.limit, args.seed, args.holdout)
    rendered = model.config.uses_vision or args.synthetic
    for folder in [Path(args.out), *folders]:
        score = score_replaced(folder, holdout, rendered, args.holdout_failure_rate, "cpu", args.selection_camera,
                               args.scene_style)
        recovery = f", recovery {score['recovery_total']:.2f} %" if score.get("recovery_steps") else ""
        print(f"{folder}: hold-out total {score['total']:.2f} %{recovery}, selection {score['selection']:.2f}")
    return 0


def register_frame_check(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "frame-check", help="fit a row's frame check: frames that contradict their detections are read as no frame",
        description="Fit the frame check of a row reading RGB and boxes with a frozen RGB encoder (full, current): a "
                    "small ViT over the frame's E^O and its box mask that tells the frame's own image from another "
                    "episode's. Trained on --episodes ALFRED train annotations outside the train hold-out, rendered "
                    "as the row was trained (its failure rate and scene style); the threshold withdraws "
                    "--false-alarm of the hold-out's own frames (renderer's frames and the selection camera). A "
                    "frame below it is then read as the black frame, which frame dropout taught the row to read as "
                    "no frame, so that the row falls back on its detections and sub-goal history. Writes --out: "
                    "the checkpoint with the check, and frame_check.json (threshold, losses, share of own, other "
                    "episodes' and noise frames withdrawn on the hold-out). Never reads valid_seen.")
    add_alfred_args(parser, split=None)
    parser.add_argument("--checkpoint", required=True, help="the row's checkpoint (a folder or a shipped name)")
    parser.add_argument("--out", required=True, help="checkpoint folder to write")
    parser.add_argument("--episodes", type=int, default=2500, help="train annotations to render (default 2500)")
    parser.add_argument("--epochs", type=int, default=8, help="epochs (default 8)")
    parser.add_argument("--batch-size", type=int, default=128, help="own frames per update (default 128)")
    parser.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (default 1e-3)")
    parser.add_argument("--false-alarm", type=float, default=0.02,
                        help="share of the hold-out's own frames the check may withdraw (default 0.02)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--frame-cache-dir", default="",
                        help="keep the cached frame inputs in memory-mapped files in this folder (default memory)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_frame_check)


def run_frame_check(args: argparse.Namespace) -> int:
    from hapfi_ros.training.frame_check import FrameCheckOptions, fit_frame_check

    report = fit_frame_check(FrameCheckOptions(
        checkpoint=str(find_shipped_model(args.checkpoint)), alfred_dir=args.alfred_dir, out=args.out,
        episodes=args.episodes, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
        false_alarm=args.false_alarm, seed=args.seed, frame_cache_dir=args.frame_cache_dir,
        progress=not args.no_progress))
    print(f"frame check in {args.out}: threshold {report['threshold']}, frames withdrawn on the hold-out: "
          + ", ".join(f"{name} {share:.1f} %" for name, share in report["withdrawn_percent"].items()))
    return 0
