"""Arguments and output helpers shared by the sub-commands."""

from __future__ import annotations

import argparse
import json
from typing import Any

from hapfi_ros.vocab import NAVIGATE_TARGETS


def add_alfred_args(parser: argparse.ArgumentParser, split: str | None = "valid_seen") -> None:
    """``--alfred-dir`` and ``--split``, as every command that reads ALFRED takes them."""
    parser.add_argument("--alfred-dir", required=True,
                        help="a json_2.1.0 folder (holding the split folders) or an ALFRED .tar.xz file")
    if split is not None:
        parser.add_argument("--split", default=split, help=f"split to read (default {split})")


def add_navigate_arg(parser: argparse.ArgumentParser, default: str | None = "location",
                     default_help: str | None = None) -> None:
    """``--navigate-target``; ``default_help`` says what the default is where it is not a fixed value."""
    parser.add_argument("--navigate-target", choices=NAVIGATE_TARGETS, default=default,
                        help="Navigate destination: ALFRED's location (e.g. CounterTop) or the next "
                             f"interaction's object (e.g. Apple); default {default_help or default}")


def print_json_last(result: dict[str, Any]) -> None:
    """Print one JSON object as the last line of standard output."""
    print(json.dumps(result, sort_keys=True))
