"""What computes the planner step: torch (the model itself) or ONNX Runtime (the step ``hapfi export`` wrote).

A step is one call of an engine: the current frame's encoders, the sub-goal text, both fusion blocks, the grid
ViT and the heads, from the cached instruction embedding and the history mean (``STEP_INPUTS``, ``None`` where
the row reads no such input) to the heads' logits and the current frame's embedding. ``streaming.step_together``
builds the inputs, decodes and keeps the history, whichever engine computes. The instruction encoder stays on
torch (once per episode, at ``reset``).

ONNX Runtime runs the step on the CPU about 1.5x faster than torch eager on one thread (docs/performance.md).
Its graph, ``model.onnx`` in the checkpoint folder, records the checkpoint's fingerprint; a graph exported from
other weights is refused, saying the ``hapfi export`` command to run (``model.export`` writes it). This module
loads without torch (the node's parameters and the command line read ``ENGINES``); the engines import it.
"""

from __future__ import annotations

import hashlib
import importlib.util
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import HAPFIConfig

if TYPE_CHECKING:
    from torch import Tensor

    from hapfi_ros.model.hapfi import HAPFI

ENGINES: tuple[str, ...] = ("torch", "onnxruntime")
#: The exported step's file name in a checkpoint folder.
ONNX_FILE = "model.onnx"
#: Every input a step may take, in the graph's order.
STEP_INPUTS: tuple[str, ...] = ("rgb", "boxes", "instruction", "instruction_mask", "subgoal_ids", "subgoal_mask",
                                "history", "history_count")
#: The ONNX metadata key holding the fingerprint of the checkpoint a graph was exported from.
FINGERPRINT_KEY = "hapfi.checkpoint_sha256"
#: The checkpoint files a graph is exported from (``checkpoint.save_checkpoint``'s weights and config).
FINGERPRINTED_FILES: tuple[str, ...] = ("config.json", "model.safetensors")

StepInputs = Mapping[str, "Tensor | None"]


class StepEngine(Protocol):
    """One step of a batch: ``STEP_INPUTS`` -> (logits of each head (B, classes), current frame (B, P, Dv) or
    None for a row without frames)."""

    def __call__(self, inputs: StepInputs) -> tuple[dict[str, Tensor], Tensor | None]: ...


def step_inputs(config: HAPFIConfig) -> tuple[str, ...]:
    """The ``STEP_INPUTS`` a row reads."""
    reads = {"rgb": config.uses_rgb, "boxes": config.uses_boxes, "subgoal_ids": config.uses_subgoals,
             "subgoal_mask": config.uses_subgoals, "history": config.uses_visual_history,
             "history_count": config.uses_visual_history}
    return tuple(name for name in STEP_INPUTS if reads.get(name, True))


def step_outputs(config: HAPFIConfig) -> tuple[str, ...]:
    """The exported graph's outputs: the heads' logits, and the current frame's embedding where the row has one."""
    from hapfi_ros.model.heads import HEADS

    return (*HEADS, "current") if config.uses_vision else HEADS


@dataclass(frozen=True)
class TorchStep:
    """The step on the model itself (``HAPFI.encode_frames``, then its forward); equal for one model."""

    model: HAPFI

    def __call__(self, inputs: StepInputs) -> tuple[dict[str, Tensor], Tensor | None]:
        model = self.model
        current = model.encode_frames(inputs["rgb"], inputs["boxes"]) if model.config.uses_vision else None
        logits = model(None, inputs["instruction_mask"], inputs["subgoal_ids"], inputs["subgoal_mask"], current,
                       inputs["history"], inputs["history_count"], instruction_embedding=inputs["instruction"])
        return logits, current


def checkpoint_fingerprint(folder: str | Path) -> str:
    """sha256 over the checkpoint's weights and config (``FINGERPRINTED_FILES``)."""
    digest = hashlib.sha256()
    for name in FINGERPRINTED_FILES:
        path = Path(folder) / name
        if not path.is_file():
            raise InvalidInput(f"{folder} is not a checkpoint folder: no {name}")
        digest.update(path.read_bytes())
    return digest.hexdigest()


def export_command(folder: str | Path) -> str:
    return f"hapfi export --checkpoint {folder}"


class OnnxRuntimeStep:
    """The step run by an ONNX Runtime CPU session on an exported ``model.onnx``, on ``threads`` threads."""

    def __init__(self, path: str | Path, config: HAPFIConfig, threads: int = 1):
        import onnxruntime
        import torch

        self._tensor = torch.from_numpy
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        options.log_severity_level = 3
        try:
            self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime's errors (Fail, InvalidProtobuf, ...) derive from Exception alone
            raise InvalidInput(f"ONNX Runtime cannot load {path}: {error}") from None
        self.input_names = step_inputs(config)
        self.output_names = step_outputs(config)
        inputs = tuple(value.name for value in self.session.get_inputs())
        outputs = tuple(value.name for value in self.session.get_outputs())
        if inputs != self.input_names or outputs != self.output_names:
            raise InvalidInput(f"{path} takes {inputs} and gives {outputs}, the {config.row} row's step "
                               f"{self.input_names} and {self.output_names}: export it again")

    @property
    def fingerprint(self) -> str:
        return self.session.get_modelmeta().custom_metadata_map.get(FINGERPRINT_KEY, "")

    def __call__(self, inputs: StepInputs) -> tuple[dict[str, Tensor], Tensor | None]:
        feeds = {name: inputs[name].numpy(force=True) for name in self.input_names}
        outputs = dict(zip(self.output_names, self.session.run(None, feeds), strict=True))
        current = outputs.pop("current", None)
        return ({name: self._tensor(value) for name, value in outputs.items()},
                None if current is None else self._tensor(current))


def onnxruntime_missing() -> bool:
    return importlib.util.find_spec("onnxruntime") is None


def load_engine(name: str, model: HAPFI, checkpoint: str | Path | None = None, device: str = "cpu") -> StepEngine:
    """The engine ``name`` (``ENGINES``) for ``model``; onnxruntime runs ``checkpoint``'s ``model.onnx``, which
    must have been exported from that checkpoint's weights, on CPU with torch's thread count."""
    import torch

    if name == "torch":
        return TorchStep(model)
    if name != "onnxruntime":
        raise InvalidInput(f"unknown engine {name!r}; choose one of {', '.join(ENGINES)}")
    if checkpoint is None:
        raise InvalidInput("the onnxruntime engine needs the checkpoint folder that holds the exported model.onnx")
    if torch.device(device).type != "cpu":
        raise InvalidInput(f"the onnxruntime engine runs on the CPU, not {device!r}: use engine torch there")
    if onnxruntime_missing():
        raise InvalidInput("the onnxruntime engine needs onnxruntime: pip install -r requirements.txt "
                           "(or use engine torch)")
    path = Path(checkpoint) / ONNX_FILE
    if not path.is_file():
        raise InvalidInput(f"no {path}: export the step first with `{export_command(checkpoint)}`")
    engine = OnnxRuntimeStep(path, model.config, torch.get_num_threads())
    if engine.fingerprint != checkpoint_fingerprint(checkpoint):
        raise InvalidInput(f"{path} was exported from other weights than {checkpoint}'s (older than the "
                           f"checkpoint?): export it again with `{export_command(checkpoint)}`")
    return engine
