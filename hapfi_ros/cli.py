"""The ``hapfi`` command: data, training, evaluation, rendering and scoring."""

from __future__ import annotations

import argparse
import importlib
import sys

from hapfi_ros import __version__
from hapfi_ros.errors import InvalidInput

#: Modules that each add one or more sub-commands through ``register(subparsers)``.
COMMAND_MODULES: tuple[str, ...] = (
    "hapfi_ros.commands.data",
    "hapfi_ros.commands.score",
    "hapfi_ros.commands.train",
    "hapfi_ros.commands.evaluate",
    "hapfi_ros.commands.baseline",
    "hapfi_ros.commands.synth",
    "hapfi_ros.commands.rollout",
    "hapfi_ros.commands.export",
    "hapfi_ros.demo",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hapfi", description="HAPFI next-sub-goal planner: data, training, evaluation, scoring.")
    parser.add_argument("--version", action="version", version=f"hapfi_ros {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMAND_MODULES:
        importlib.import_module(module).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (InvalidInput, FileNotFoundError, NotADirectoryError) as error:
        print(f"hapfi {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hapfi {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
