"""``hapfi train``: train one Table 1 row of HAPFI on ALFRED train (``torchrun`` for several processes)."""

from __future__ import annotations

import argparse

from hapfi_ros.commands.common import add_alfred_args, add_navigate_arg
from hapfi_ros.model.config import ROWS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train", help="train a HAPFI row on ALFRED train (validation on a train hold-out)",
        description="Train HAPFI on ALFRED train with teacher forcing. Validation after each epoch runs on a "
                    "held-out slice of train trajectories (never valid_seen); the best checkpoint is kept in "
                    "--out with train_log.jsonl and training.png. Visual rows train on synthetic episodes "
                    "rendered on the fly. Several processes: torchrun --nproc-per-node N -m hapfi_ros.cli train ...")
    add_alfred_args(parser, split=None)
    parser.add_argument("--row", choices=ROWS, default="lang", help="Table 1 row (default lang)")
    parser.add_argument("--preset", choices=("small", "paper"), default="small", help="model size (default small)")
    parser.add_argument("--out", required=True, help="checkpoint folder to write, e.g. models/hapfi-lang")
    add_navigate_arg(parser)
    parser.add_argument("--epochs", type=int, default=3, help="epochs (default 3)")
    parser.add_argument("--batch-size", type=int, default=256,
                        help="steps per global batch; whole episodes stay together (default 256)")
    parser.add_argument("--lr", type=float, default=5e-4, help="peak learning rate (default 5e-4)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--resume", action="store_true", help="continue from the last finished epoch in --out")
    parser.add_argument("--limit", type=int, default=0,
                        help="use N train episodes drawn at random with the seed (default all)")
    parser.add_argument("--synthetic", action="store_true",
                        help="language row: train on rendered episodes with failures, as the visual rows do")
    parser.add_argument("--holdout", type=float, default=0.05, help="fraction of train trajectories held out")
    parser.add_argument("--failure-rate", type=float, default=0.3,
                        help="probability that a rendered episode gets injected failures (visual rows and "
                             "--synthetic; default 0.3)")
    parser.add_argument("--init-from", default="", metavar="CHECKPOINT",
                        help="start from this checkpoint's tokenizer and language side (e.g. a visual row "
                             "from models/hapfi-lang); matching tensors are copied")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--overrides", default="", help="JSON object of model config overrides")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hapfi_ros.training.trainer import TrainOptions, train

    result = train(TrainOptions(
        alfred_dir=args.alfred_dir, out=args.out, row=args.row, preset=args.preset,
        navigate_target=args.navigate_target, epochs=args.epochs, batch_steps=args.batch_size, lr=args.lr,
        seed=args.seed, resume=args.resume, holdout_fraction=args.holdout, limit=args.limit,
        failure_rate=args.failure_rate, synthetic=args.synthetic, init_from=args.init_from, device=args.device,
        overrides=args.overrides,
        progress=not args.no_progress))
    print(f"best hold-out total {result['best_holdout_total']:.2f} %, checkpoint in {result['out']}")
    return 0
