"""``hapfi --help`` and every sub-command's ``--help`` answer at once: the parsers are built from light modules,
torch and the other heavy libraries load only in the functions that use them."""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hapfi_ros.cli import build_parser

HAPFI = Path(sys.prefix) / "bin" / "hapfi"
#: Libraries that take from a fifth of a second (cv2) to seconds (torch) to import.
HEAVY = ("torch", "cv2", "rosbags", "tqdm", "matplotlib", "safetensors", "tokenizers")
#: A generous guard for a loaded 2-core machine: about 0.3 s each here (6 s before torch left the parsers).
HELP_LIMIT_S = 3.0


def command_lines() -> list[list[str]]:
    """``[]`` and every sub-command (and sub-sub-command) of ``hapfi``."""
    lines: list[list[str]] = [[]]
    pending = [([], build_parser())]
    while pending:
        prefix, parser = pending.pop()
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, child in action.choices.items():
                    lines.append([*prefix, name])
                    pending.append(([*prefix, name], child))
    return lines


def test_building_the_parsers_imports_no_heavy_library():
    code = ("import sys; from hapfi_ros.cli import build_parser; build_parser(); "
            f"print(' '.join(name for name in {HEAVY!r} if name in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "", f"imported while building the parsers: {result.stdout}"


def test_every_command_line_is_listed():
    names = {" ".join(line) for line in command_lines()}
    assert {"", "evaluate", "rollout", "synth", "train", "demo", "score", "data", "data stats"} <= names


@pytest.mark.parametrize("line", command_lines(), ids=lambda line: " ".join(line) or "hapfi")
def test_help_answers_within_the_limit(line):
    started = time.monotonic()
    result = subprocess.run([str(HAPFI), *line, "--help"], capture_output=True, text=True, timeout=60)
    took_s = time.monotonic() - started
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"usage: {' '.join(['hapfi', *line])}"), result.stdout[:200]
    assert took_s < HELP_LIMIT_S, f"hapfi {' '.join(line)} --help took {took_s:.2f} s"
