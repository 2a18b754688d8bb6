"""What computes the planner step: torch (the model itself) or ONNX Runtime (the step exported by ``hapfi export``).

A step is one call of an engine: the current frame's encoders, the sub-goal text, both fusion blocks, the grid
ViT and the heads, from the cached instruction embedding and the history mean (``STEP_INPUTS``, ``None`` where
the row reads no such input) to the heads' logits and the current frame's embedding. ``streaming.step_together``
builds the inputs, decodes and keeps the history, whichever engine computes. The instruction encoder stays on
torch (once per episode, at ``reset``).

ONNX Runtime runs the step on the CPU about 1.5x faster than torch eager on one thread (docs/performance.md).
Its graph, ``model.onnx`` in the checkpoint folder, records the checkpoint's fingerprint; a graph exported from
other weights is refused, saying the ``hapfi export`` command to run.
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import torch
import torch.nn.functional as functional
from torch import Tensor, nn

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import HAPFIConfig
from hapfi_ros.model.encoders import embedded_patch_tokens
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.heads import HEADS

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
#: Largest |logit difference| ``check_export`` accepts between the graph and torch (float32; 6e-5 is typical).
EXPORT_TOLERANCE = 1e-3

StepInputs = Mapping[str, Tensor | None]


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


class StepGraph(nn.Module):
    """The step as one pure function of the row's ``step_inputs``, for export: ``TorchStep``'s computation,
    except that the box patches sum the encoder's patch table by a gather and a sum (``BoxEncoder.embed_patches``
    uses ``embedding_bag``, which the ONNX exporter turns into a loop over the patches, 40x slower)."""

    def __init__(self, model: HAPFI):
        super().__init__()
        self.model = model
        self.input_names = step_inputs(model.config)
        if model.boxes is not None:
            with torch.inference_mode():
                table = model.boxes.patch_table().clone()                              # (Q, C, Dv)
            positions, classes, width = table.shape
            self.register_buffer("box_table", table.reshape(positions * classes, width), persistent=False)
            self.register_buffer("box_offsets", torch.arange(positions) * classes, persistent=False)

    def embed_boxes(self, boxes: Tensor) -> Tensor:
        # boxes (N, S, S) int64 -> (N, P, Dv), as BoxEncoder.forward
        vit = self.model.boxes.vit
        size, patch = vit.config.image_size, vit.config.patch_size
        count, cells = boxes.shape[0], size // patch
        classes = (boxes.view(count, cells, patch, cells, patch).transpose(2, 3)
                   .reshape(count * cells * cells, patch * patch))
        patches = functional.embedding(classes + self.box_offsets, self.box_table).sum(1)
        patches = patches + vit.embeddings.patch_embeddings.projection.bias
        return embedded_patch_tokens(vit, patches.view(count, cells * cells, -1))

    def forward(self, *values: Tensor) -> tuple[Tensor, ...]:
        inputs = dict.fromkeys(STEP_INPUTS) | dict(zip(self.input_names, values, strict=True))
        model = self.model
        current = None
        if model.rgb is not None:
            current = model.rgb(inputs["rgb"])
        if model.boxes is not None:
            boxes = self.embed_boxes(inputs["boxes"])
            current = boxes if current is None else current + boxes
        logits = model(None, inputs["instruction_mask"], inputs["subgoal_ids"], inputs["subgoal_mask"], current,
                       inputs["history"], inputs["history_count"], instruction_embedding=inputs["instruction"])
        return tuple(logits[name] for name in HEADS) + ((current,) if current is not None else ())


def random_step_inputs(config: HAPFIConfig, batch: int, instruction_tokens: int, subgoal_tokens: int,
                       seed: int) -> dict[str, Tensor]:
    """Random values of the row's ``step_inputs`` (masks: a random length of at least 2 tokens per row)."""
    generator = torch.Generator().manual_seed(seed)

    def mask(tokens: int) -> Tensor:
        lengths = torch.randint(2, tokens + 1, (batch, 1), generator=generator)
        return torch.arange(tokens)[None] < lengths

    size, patches = config.image_size, config.num_patches
    values = {"rgb": torch.rand(batch, 3, size, size, generator=generator),
              "boxes": torch.randint(0, config.n_box_classes, (batch, size, size), generator=generator),
              "instruction": torch.randn(batch, instruction_tokens, config.text_width, generator=generator),
              "instruction_mask": mask(instruction_tokens),
              "subgoal_ids": torch.randint(0, config.text_vocab_size, (batch, subgoal_tokens), generator=generator),
              "subgoal_mask": mask(subgoal_tokens),
              "history": torch.randn(batch, patches, config.vision_width, generator=generator),
              "history_count": torch.randint(0, config.history_length + 1, (batch,), generator=generator)}
    return {name: values[name] for name in step_inputs(config)}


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


def export_onnx(model: HAPFI, folder: str | Path, path: str | Path) -> None:
    """Write the step of ``model`` (loaded from checkpoint ``folder``) to ``path`` as ONNX: batch and text
    lengths dynamic, the checkpoint's fingerprint in the metadata. Needs onnx and onnxscript."""
    missing = [name for name in ("onnx", "onnxscript") if importlib.util.find_spec(name) is None]
    if missing:
        raise InvalidInput(f"exporting to ONNX needs {' and '.join(missing)}: pip install -r requirements.txt")
    config = model.config
    graph = StepGraph(model.eval()).eval()
    # batch 2 and unequal text lengths, so that none of them is specialised to the example's
    example = random_step_inputs(config, 2, config.max_instruction_tokens, config.max_subgoal_tokens - 1, seed=0)
    batch = torch.export.Dim("batch", min=1, max=1024)
    instruction = torch.export.Dim("instruction", min=2, max=config.max_instruction_tokens)
    subgoals = torch.export.Dim("subgoals", min=2, max=config.max_subgoal_tokens)
    dims = {"rgb": {0: batch}, "boxes": {0: batch}, "instruction": {0: batch, 1: instruction},
            "instruction_mask": {0: batch, 1: instruction}, "subgoal_ids": {0: batch, 1: subgoals},
            "subgoal_mask": {0: batch, 1: subgoals}, "history": {0: batch}, "history_count": {0: batch}}
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)  # "torchvision is not installed" and the like
    try:
        with warnings.catch_warnings(action="ignore"), torch.no_grad():
            program = torch.onnx.export(graph, tuple(example.values()), dynamo=True,
                                        dynamic_shapes=(tuple(dims[name] for name in example),),  # *values
                                        input_names=list(example), output_names=list(step_outputs(config)),
                                        optimize=True, verbose=False)
    finally:
        exporter_log.setLevel(level)
    program.model.metadata_props[FINGERPRINT_KEY] = checkpoint_fingerprint(folder)
    program.save(str(path), external_data=False)


def check_export(model: HAPFI, engine: StepEngine, trials: int = 4) -> float:
    """Largest |logit or embedding difference| between ``engine`` and ``TorchStep`` on random inputs of several
    batch sizes and text lengths (the sub-goal text shorter and longer than the instruction); raises when
    it exceeds ``EXPORT_TOLERANCE`` or an argmax differs."""
    config = model.config
    reference = TorchStep(model)
    largest = 0.0
    shapes = [(1, config.max_instruction_tokens, 3), (3, 5, config.max_subgoal_tokens), (2, 7, 11), (1, 2, 2)]
    for trial, (batch, instruction_tokens, subgoal_tokens) in enumerate(shapes[:trials]):
        inputs = dict.fromkeys(STEP_INPUTS) | random_step_inputs(config, batch, instruction_tokens,
                                                                 subgoal_tokens, seed=trial + 1)
        with torch.inference_mode():
            expected, expected_current = reference(inputs)
        got, current = engine(inputs)
        for name in HEADS:
            largest = max(largest, float((expected[name] - got[name]).abs().max()))
            if not torch.equal(expected[name].argmax(-1), got[name].argmax(-1)):
                raise InvalidInput(f"the exported step's {name} argmax differs from torch's (batch {batch}, "
                                   f"text lengths {instruction_tokens} and {subgoal_tokens})")
        if expected_current is not None:
            largest = max(largest, float((expected_current - current).abs().max()))
    if largest > EXPORT_TOLERANCE:
        raise InvalidInput(f"the exported step differs from torch by {largest:.2e} (at most {EXPORT_TOLERANCE})")
    return largest


class OnnxRuntimeStep:
    """The step run by an ONNX Runtime CPU session on an exported ``model.onnx``, on ``threads`` threads."""

    def __init__(self, path: str | Path, config: HAPFIConfig, threads: int = 1):
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        options.log_severity_level = 3
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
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
        return ({name: torch.from_numpy(value) for name, value in outputs.items()},
                None if current is None else torch.from_numpy(current))


def onnxruntime_missing() -> bool:
    return importlib.util.find_spec("onnxruntime") is None


def load_engine(name: str, model: HAPFI, checkpoint: str | Path | None = None, device: str = "cpu") -> StepEngine:
    """The engine ``name`` (``ENGINES``) for ``model``; onnxruntime runs ``checkpoint``'s ``model.onnx``, which
    must have been exported from that checkpoint's weights, on CPU with torch's thread count."""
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
