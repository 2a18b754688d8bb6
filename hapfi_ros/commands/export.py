"""``hapfi export``: the planner step and instruction encoder of a checkpoint as ONNX, for the planner's
onnxruntime engine."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from hapfi_ros.paths import DEFAULT_MODEL, find_shipped_model


def register(subparsers: argparse._SubParsersAction) -> None:
    command = subparsers.add_parser(
        "export", help="write a checkpoint's planner as ONNX (model.onnx, instruction.onnx) for the onnxruntime "
                       "engine",
        description="Exports one planner step (the current frame's encoders, the sub-goal text, the fusion blocks "
                    "and the heads) and the instruction encoder (batch and text lengths dynamic) with torch.onnx's "
                    "dynamo exporter, then runs them with ONNX Runtime beside torch on random inputs and says done "
                    "only if they agree. The planner's engine onnxruntime (node parameter engine, hapfi rollout "
                    "--engine) reads CHECKPOINT/model.onnx and CHECKPOINT/instruction.onnx, without torch, and "
                    "refuses graphs exported from other weights.")
    command.add_argument("--checkpoint", default=DEFAULT_MODEL,
                         help=f"a checkpoint folder or a shipped name (default {DEFAULT_MODEL})")
    command.add_argument("--out", type=Path, metavar="DIR",
                         help="the folder to write the graphs into (default CHECKPOINT, where the planner looks)")
    command.set_defaults(func=run_export)


def run_export(args: argparse.Namespace) -> int:
    from hapfi_ros.errors import InvalidInput
    from hapfi_ros.model.checkpoint import load_checkpoint
    from hapfi_ros.model.engines import ONNX_FILES, OnnxRuntimeStep, onnxruntime_missing
    from hapfi_ros.model.export import check_export, export_onnx

    if onnxruntime_missing():
        raise InvalidInput("checking the export needs onnxruntime: pip install -r requirements.txt")
    folder = find_shipped_model(args.checkpoint)
    out = args.out or folder
    model, _, _ = load_checkpoint(folder)
    started = time.perf_counter()
    export_onnx(model, folder, out)
    exported = time.perf_counter() - started
    difference = check_export(model, OnnxRuntimeStep(out, model.config))
    print(f"{out}: the {model.config.row} row's {' and '.join(ONNX_FILES)} exported in {exported:.1f} s; ONNX "
          "Runtime and torch agree "
          f"on random inputs (largest difference {difference:.1e}, same argmax)")
    return 0
