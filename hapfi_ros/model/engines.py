"""What computes the planner: torch (the model itself) or ONNX Runtime (the graphs ``hapfi export`` wrote).

A step is one call of an engine: the current frame's encoders, the sub-goal text, both fusion blocks, the grid
ViT and the heads, from the cached instruction embedding and the history mean (``STEP_INPUTS``, ``None`` where
the row reads no such input) to the heads' logits and the current frame's embedding. The engine also encodes the
instruction (``encode_instruction``, once per episode, at ``reset``) and carries the row's config. Engines take
and give numpy arrays; ``streaming.step_together`` builds the inputs, decodes and keeps the history, whichever
engine computes.

ONNX Runtime runs the step on the CPU about 1.5x faster than torch eager on one thread (docs/performance.md),
and needs no torch: ``onnxruntime_engine`` loads it from a checkpoint's config and graphs alone. Its graphs,
``model.onnx`` and ``instruction.onnx`` in the checkpoint folder, record the checkpoint's fingerprint; graphs
exported from other weights are refused, saying the ``hapfi export`` command to run (``model.export`` writes
them). This module imports torch only inside ``TorchStep`` and ``load_engine``.
"""

from __future__ import annotations

import hashlib
import importlib.util
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import HAPFIConfig

if TYPE_CHECKING:
    from hapfi_ros.model.hapfi import HAPFI

ENGINES: tuple[str, ...] = ("torch", "onnxruntime")
#: The exported step's file name in a checkpoint folder.
ONNX_FILE = "model.onnx"
#: The exported instruction encoder's (``HAPFI.encode_instruction``) file name beside it.
INSTRUCTION_FILE = "instruction.onnx"
#: The exported graphs in a checkpoint folder, which every onnxruntime engine loads.
ONNX_FILES: tuple[str, ...] = (ONNX_FILE, INSTRUCTION_FILE)
#: The instruction encoder's inputs (ids (B, T) int64, mask (B, T) bool) and output (B, T, Dt).
INSTRUCTION_INPUTS: tuple[str, ...] = ("instruction_ids", "instruction_mask")
INSTRUCTION_OUTPUTS: tuple[str, ...] = ("instruction",)
#: Every input a step may take, in the graph's order.
STEP_INPUTS: tuple[str, ...] = ("rgb", "boxes", "instruction", "instruction_mask", "subgoal_ids", "subgoal_mask",
                                "history", "history_count")
#: The step output saying which frames passed the row's frame check ((B,) bool), where the row has one.
FRAME_PASSED = "frame_passed"
#: The ONNX metadata key holding the fingerprint of the checkpoint a graph was exported from.
FINGERPRINT_KEY = "hapfi.checkpoint_sha256"
#: The checkpoint files a graph is exported from (``checkpoint.save_checkpoint``'s weights and config).
FINGERPRINTED_FILES: tuple[str, ...] = ("config.json", "model.safetensors")

StepInputs = Mapping[str, "np.ndarray | None"]


class StepEngine(Protocol):
    """One step of a batch: ``STEP_INPUTS`` -> (the logits of each head (B, classes) and, where the row checks
    its frames, ``FRAME_PASSED`` (B,) bool; the current frame (B, P, Dv) or None for a row without frames); and
    the instruction encoder, for the row ``config``."""

    @property
    def config(self) -> HAPFIConfig: ...

    def encode_instruction(self, ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """E^I: (B, T) int64 ids and bool mask -> (B, T, Dt) float32."""
        ...

    def __call__(self, inputs: StepInputs) -> tuple[dict[str, np.ndarray], np.ndarray | None]: ...


def step_inputs(config: HAPFIConfig) -> tuple[str, ...]:
    """The ``STEP_INPUTS`` a row reads."""
    reads = {"rgb": config.uses_rgb, "boxes": config.uses_boxes, "subgoal_ids": config.uses_subgoals,
             "subgoal_mask": config.uses_subgoals, "history": config.uses_visual_history,
             "history_count": config.uses_visual_history}
    return tuple(name for name in STEP_INPUTS if reads.get(name, True))


def step_outputs(config: HAPFIConfig) -> tuple[str, ...]:
    """The exported graph's outputs: the heads' logits, which frames passed the check where the row has one, and
    the current frame's embedding where the row reads frames."""
    from hapfi_ros.model.heads import HEADS

    return (*HEADS, *((FRAME_PASSED,) if config.uses_frame_check else ()),
            *(("current",) if config.uses_vision else ()))


@dataclass(frozen=True)
class TorchStep:
    """The step on the model itself (``HAPFI.encode_frames``, then its forward), on the model's device, the
    arrays converted at the call; equal for one model."""

    model: HAPFI

    @property
    def config(self) -> HAPFIConfig:
        return self.model.config

    def encode_instruction(self, ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
        import torch

        ids, mask = self._tensors(ids, mask)
        with torch.inference_mode():
            return self.model.encode_instruction(ids, mask).cpu().numpy()

    def __call__(self, inputs: StepInputs) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        import torch

        model = self.model
        values = dict(zip(STEP_INPUTS, self._tensors(*(inputs[name] for name in STEP_INPUTS)), strict=True))
        current = passed = None
        with torch.inference_mode():
            if model.config.uses_vision:
                current, passed = model.encode_checked_frames(values["rgb"], values["boxes"])
            outputs = model(None, values["instruction_mask"], values["subgoal_ids"], values["subgoal_mask"], current,
                            values["history"], values["history_count"], instruction_embedding=values["instruction"])
        if passed is not None:
            outputs[FRAME_PASSED] = passed
        return ({name: value.cpu().numpy() for name, value in outputs.items()},
                None if current is None else current.cpu().numpy())

    def _tensors(self, *arrays: np.ndarray | None) -> list:
        """The arrays as tensors on the model's device (None stays None)."""
        import torch

        device = next(self.model.parameters()).device
        return [None if array is None else torch.from_numpy(array).to(device) for array in arrays]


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
    """The step and the instruction encoder run by ONNX Runtime CPU sessions on the graphs ``hapfi export``
    wrote into ``folder`` (``ONNX_FILES``), on ``threads`` threads (0: ONNX Runtime's default, one per core)."""

    def __init__(self, folder: str | Path, config: HAPFIConfig, threads: int = 1):
        import onnxruntime

        self.config = config
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        options.log_severity_level = 3
        folder = Path(folder)
        self.input_names, self.output_names = step_inputs(config), step_outputs(config)
        self.session = _session(onnxruntime, folder / ONNX_FILE, options, self.input_names, self.output_names,
                                f"the {config.row} row's step")
        self.instruction_session = _session(onnxruntime, folder / INSTRUCTION_FILE, options, INSTRUCTION_INPUTS,
                                            INSTRUCTION_OUTPUTS, "the instruction encoder")

    @property
    def fingerprints(self) -> dict[str, str]:
        """The checkpoint fingerprint each graph records, by file name."""
        return {name: session.get_modelmeta().custom_metadata_map.get(FINGERPRINT_KEY, "")
                for name, session in ((ONNX_FILE, self.session), (INSTRUCTION_FILE, self.instruction_session))}

    def encode_instruction(self, ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return self.instruction_session.run(None, dict(zip(INSTRUCTION_INPUTS, (ids, mask), strict=True)))[0]

    def __call__(self, inputs: StepInputs) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        feeds = {name: inputs[name] for name in self.input_names}
        outputs = dict(zip(self.output_names, self.session.run(None, feeds), strict=True))
        current = outputs.pop("current", None)
        return outputs, current


def _session(onnxruntime, path: Path, options, input_names: tuple[str, ...], output_names: tuple[str, ...],
             what: str):
    """An ONNX Runtime CPU session on ``path``, refused unless its inputs and outputs are ``what``'s."""
    try:
        session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime's errors (Fail, InvalidProtobuf, ...) derive from Exception alone
        raise InvalidInput(f"ONNX Runtime cannot load {path}: {error}") from None
    inputs = tuple(value.name for value in session.get_inputs())
    outputs = tuple(value.name for value in session.get_outputs())
    if inputs != input_names or outputs != output_names:
        raise InvalidInput(f"{path} takes {inputs} and gives {outputs}, {what} {input_names} and {output_names}: "
                           f"export it again with `{export_command(path.parent)}`")
    return session


def onnxruntime_missing() -> bool:
    return importlib.util.find_spec("onnxruntime") is None


def load_engine(name: str, model: HAPFI, checkpoint: str | Path | None = None, device: str = "cpu") -> StepEngine:
    """The engine ``name`` (``ENGINES``) for ``model``; onnxruntime runs ``checkpoint``'s graphs
    (``onnxruntime_engine``) on torch's thread count."""
    if name == "torch":
        return TorchStep(model)
    if name != "onnxruntime":
        raise InvalidInput(f"unknown engine {name!r}; choose one of {', '.join(ENGINES)}")
    import torch

    return onnxruntime_engine(model.config, checkpoint, device, torch.get_num_threads())


def onnxruntime_engine(config: HAPFIConfig, checkpoint: str | Path | None, device: str = "cpu",
                       threads: int = 0) -> OnnxRuntimeStep:
    """The onnxruntime engine of the row ``config`` on ``checkpoint``'s graphs (``ONNX_FILES``), which must have
    been exported from that checkpoint's weights; on the CPU, on ``threads`` threads (0: one per core). No torch."""
    if checkpoint is None:
        raise InvalidInput("the onnxruntime engine needs the checkpoint folder that holds the exported "
                           f"{' and '.join(ONNX_FILES)}")
    if str(device).split(":")[0] != "cpu":
        raise InvalidInput(f"the onnxruntime engine runs on the CPU, not {device!r}: use engine torch there")
    if onnxruntime_missing():
        raise InvalidInput("the onnxruntime engine needs onnxruntime: pip install -r requirements.txt "
                           "(or use engine torch)")
    folder = Path(checkpoint)
    for name in ONNX_FILES:
        if not (folder / name).is_file():
            raise InvalidInput(f"no {folder / name}: export the planner first with `{export_command(checkpoint)}`")
    engine = OnnxRuntimeStep(folder, config, threads)
    fingerprint = checkpoint_fingerprint(folder)
    for name, recorded in engine.fingerprints.items():
        if recorded != fingerprint:
            raise InvalidInput(f"{folder / name} was exported from other weights than {checkpoint}'s (older than "
                               f"the checkpoint?): export it again with `{export_command(checkpoint)}`")
    return engine
