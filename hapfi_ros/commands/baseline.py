"""``hapfi train-baseline``: train the FILM-style baseline's instruction classifier on ALFRED train."""

from __future__ import annotations

import argparse

from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.commands.common import add_alfred_args, print_json_last


def register(subparsers: argparse._SubParsersAction) -> None:
    train = subparsers.add_parser(
        "train-baseline", help="train the FILM-style instruction classifier (task type and arguments)")
    add_alfred_args(train, split=None)
    train.add_argument("--out", required=True, help="folder to write model.safetensors and config.json to")
    train.add_argument("--epochs", type=int, default=20, help="training epochs (default 20)")
    train.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    train.add_argument("--holdout", type=float, default=0.1,
                       help="fraction of train trajectories held out to pick the best epoch (default 0.1)")
    train.add_argument("--json", action="store_true", help="also print one JSON object as the last line")
    train.set_defaults(func=run_train_baseline)


def run_train_baseline(args: argparse.Namespace) -> int:
    import torch

    from hapfi_ros.errors import InvalidInput
    from hapfi_ros.training.instruction_classifier import train_classifier

    if not 0.0 <= args.holdout < 1.0:
        raise InvalidInput(f"--holdout must be in [0, 1), got {args.holdout}")
    torch.set_num_threads(min(torch.get_num_threads(), 2))
    episodes = load_episodes(args.alfred_dir, "train")
    print(f"ALFRED train: {len(episodes)} episodes from {len({e.task_id for e in episodes})} trajectories")
    model, record = train_classifier(episodes, epochs=args.epochs, seed=args.seed, holdout_fraction=args.holdout)
    model.save(args.out, training={key: value for key, value in record.items() if key != "history"}
               | {"alfred_dir": str(args.alfred_dir), "split": "train"})
    print(f"best epoch {record['best_epoch']}: held-out all-right {record['held_out']['all']:.2f}% "
          f"in {record['seconds']} s; written to {args.out}")
    if args.json:
        print_json_last({"out": str(args.out), **{k: v for k, v in record.items() if k != "history"}})
    return 0
