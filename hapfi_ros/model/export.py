"""The planner as ONNX (``hapfi export``): ``StepGraph``, the step as one pure function of its inputs, and
``InstructionGraph``, the instruction encoder; ``export_onnx`` writes both, ``check_export`` compares an engine
running them with torch."""

from __future__ import annotations

import importlib.util
import logging
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as functional
from torch import Tensor, nn

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import HAPFIConfig
from hapfi_ros.model.encoders import embedded_patch_tokens
from hapfi_ros.model.engines import (
    FINGERPRINT_KEY,
    FRAME_PASSED,
    INSTRUCTION_FILE,
    INSTRUCTION_INPUTS,
    INSTRUCTION_OUTPUTS,
    ONNX_FILE,
    STEP_INPUTS,
    StepEngine,
    TorchStep,
    checkpoint_fingerprint,
    step_inputs,
    step_outputs,
)
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.heads import HEADS

#: Largest |logit difference| ``check_export`` accepts between the graph and torch (float32; 6e-5 is typical).
EXPORT_TOLERANCE = 1e-3


class StepGraph(nn.Module):
    """The step as one pure function of the row's ``step_inputs``, for export: ``TorchStep``'s computation
    (``HAPFI.encode_checked_frames``, then its forward), except that the box patches sum the encoder's patch
    table by a gather and a sum (``BoxEncoder.embed_patches`` uses ``embedding_bag``, which the ONNX exporter
    turns into a loop over the patches, 40x slower)."""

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
        encoder = self.model.boxes
        classes = encoder.patch_classes(boxes)                                        # (N * P, p * p)
        patches = functional.embedding(classes + self.box_offsets, self.box_table).sum(1)
        patches = patches + encoder.vit.embeddings.patch_embeddings.projection.bias
        return embedded_patch_tokens(encoder.vit, patches.view(boxes.shape[0], -1, patches.shape[-1]))

    def forward(self, *values: Tensor) -> tuple[Tensor, ...]:
        inputs = dict.fromkeys(STEP_INPUTS) | dict(zip(self.input_names, values, strict=True))
        model = self.model
        current = passed = None
        if model.config.uses_vision:
            boxes = self.embed_boxes(inputs["boxes"]) if model.boxes is not None else None
            current, passed = model.encode_checked_frames(inputs["rgb"], inputs["boxes"], box_embedding=boxes)
        logits = model(None, inputs["instruction_mask"], inputs["subgoal_ids"], inputs["subgoal_mask"], current,
                       inputs["history"], inputs["history_count"], instruction_embedding=inputs["instruction"])
        return (*(logits[name] for name in HEADS), *((passed,) if passed is not None else ()),
                *((current,) if current is not None else ()))


class InstructionGraph(nn.Module):
    """``HAPFI.encode_instruction`` alone, for export: ids and mask (B, T) -> E^I (B, T, Dt)."""

    def __init__(self, model: HAPFI):
        super().__init__()
        self.model = model

    def forward(self, *values: Tensor) -> Tensor:  # (ids, mask), as StepGraph takes *values
        return self.model.encode_instruction(*values)


def _random_mask(generator: torch.Generator, batch: int, tokens: int) -> Tensor:
    """(batch, tokens) bool: a random length of at least 2 tokens per row."""
    lengths = torch.randint(2, tokens + 1, (batch, 1), generator=generator)
    return torch.arange(tokens)[None] < lengths


def random_instruction_inputs(config: HAPFIConfig, batch: int, tokens: int, seed: int) -> dict[str, Tensor]:
    """Random ``INSTRUCTION_INPUTS``: ids (batch, tokens), zero at padding, and their mask."""
    generator = torch.Generator().manual_seed(seed)
    mask = _random_mask(generator, batch, tokens)
    ids = torch.randint(1, config.text_vocab_size, (batch, tokens), generator=generator) * mask
    return dict(zip(INSTRUCTION_INPUTS, (ids, mask), strict=True))


def random_step_inputs(config: HAPFIConfig, batch: int, instruction_tokens: int, subgoal_tokens: int,
                       seed: int) -> dict[str, Tensor]:
    """Random values of the row's ``step_inputs`` (masks: a random length of at least 2 tokens per row)."""
    generator = torch.Generator().manual_seed(seed)

    def mask(tokens: int) -> Tensor:
        return _random_mask(generator, batch, tokens)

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


def export_onnx(model: HAPFI, folder: str | Path, out: str | Path) -> None:
    """Write the step and the instruction encoder of ``model`` (loaded from checkpoint ``folder``) into folder
    ``out`` as ``ONNX_FILE`` and ``INSTRUCTION_FILE``: batch and text lengths dynamic, the checkpoint's
    fingerprint in the metadata. Needs onnx and onnxscript."""
    missing = [name for name in ("onnx", "onnxscript") if importlib.util.find_spec(name) is None]
    if missing:
        raise InvalidInput(f"exporting to ONNX needs {' and '.join(missing)}: pip install -r requirements.txt")
    config = model.config
    fingerprint = checkpoint_fingerprint(folder)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    batch = torch.export.Dim("batch", min=1, max=1024)
    instruction = torch.export.Dim("instruction", min=2, max=config.max_instruction_tokens)
    subgoals = torch.export.Dim("subgoals", min=2, max=config.max_subgoal_tokens)
    # batch 2 and unequal text lengths, so that none of them is specialised to the example's
    example = random_step_inputs(config, 2, config.max_instruction_tokens, config.max_subgoal_tokens - 1, seed=0)
    dims = {"rgb": {0: batch}, "boxes": {0: batch}, "instruction": {0: batch, 1: instruction},
            "instruction_mask": {0: batch, 1: instruction}, "subgoal_ids": {0: batch, 1: subgoals},
            "subgoal_mask": {0: batch, 1: subgoals}, "history": {0: batch}, "history_count": {0: batch}}
    _export(StepGraph(model.eval()).eval(), example, dims, step_outputs(config), fingerprint, out / ONNX_FILE)
    example = random_instruction_inputs(config, 2, config.max_instruction_tokens - 1, seed=0)
    dims = dict.fromkeys(INSTRUCTION_INPUTS, {0: batch, 1: instruction})
    _export(InstructionGraph(model).eval(), example, dims, INSTRUCTION_OUTPUTS, fingerprint, out / INSTRUCTION_FILE)


def _export(graph: nn.Module, example: dict[str, Tensor], dims: dict[str, dict], output_names: tuple[str, ...],
            fingerprint: str, path: Path) -> None:
    """``graph`` (called with the example's values in order) to ONNX at ``path``, with the fingerprint."""
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)  # "torchvision is not installed" and the like
    try:
        with warnings.catch_warnings(action="ignore"), torch.no_grad():
            program = torch.onnx.export(graph, tuple(example.values()), dynamo=True,
                                        dynamic_shapes=(tuple(dims[name] for name in example),),  # *values
                                        input_names=list(example), output_names=list(output_names),
                                        optimize=True, verbose=False)
    finally:
        exporter_log.setLevel(level)
    program.model.metadata_props[FINGERPRINT_KEY] = fingerprint
    program.save(str(path), external_data=False)


def check_export(model: HAPFI, engine: StepEngine, trials: int = 4) -> float:
    """Largest |logit, embedding or instruction difference| between ``engine`` and ``TorchStep`` on random
    inputs of several batch sizes and text lengths (the sub-goal text shorter and longer than the instruction);
    raises when it exceeds ``EXPORT_TOLERANCE``, an argmax differs or the frame check passes other frames."""
    config = model.config
    reference = TorchStep(model)
    largest = 0.0
    shapes = [(1, config.max_instruction_tokens, 3), (3, 5, config.max_subgoal_tokens), (2, 7, 11), (1, 2, 2)]
    for trial, (batch, instruction_tokens, subgoal_tokens) in enumerate(shapes[:trials]):
        ids, mask = (value.numpy() for value in random_instruction_inputs(config, batch, instruction_tokens,
                                                                         seed=trial + 1).values())
        difference = reference.encode_instruction(ids, mask) - engine.encode_instruction(ids, mask)
        largest = max(largest, float(np.abs(difference).max()))
        inputs = dict.fromkeys(STEP_INPUTS) | {name: value.numpy() for name, value in random_step_inputs(
            config, batch, instruction_tokens, subgoal_tokens, seed=trial + 1).items()}
        expected, expected_current = reference(inputs)
        got, current = engine(inputs)
        for name in HEADS:
            largest = max(largest, float(np.abs(expected[name] - got[name]).max()))
            if not np.array_equal(expected[name].argmax(-1), got[name].argmax(-1)):
                raise InvalidInput(f"the exported step's {name} argmax differs from torch's (batch {batch}, "
                                   f"text lengths {instruction_tokens} and {subgoal_tokens})")
        if FRAME_PASSED in expected and not np.array_equal(expected[FRAME_PASSED], got[FRAME_PASSED]):
            raise InvalidInput(f"the exported frame check passes other frames than torch's (batch {batch})")
        if expected_current is not None:
            largest = max(largest, float(np.abs(expected_current - current).max()))
    if largest > EXPORT_TOLERANCE:
        raise InvalidInput(f"the exported graphs differ from torch by {largest:.2e} (at most {EXPORT_TOLERANCE})")
    return largest
