"""The planner step as ONNX (``hapfi export``): ``StepGraph``, the step as one pure function of its inputs;
``export_onnx`` writes it, ``check_export`` compares an engine running it with torch."""

from __future__ import annotations

import importlib.util
import logging
import warnings
from pathlib import Path

import torch
import torch.nn.functional as functional
from torch import Tensor, nn

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import HAPFIConfig
from hapfi_ros.model.encoders import embedded_patch_tokens
from hapfi_ros.model.engines import (
    FINGERPRINT_KEY,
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
        encoder = self.model.boxes
        classes = encoder.patch_classes(boxes)                                        # (N * P, p * p)
        patches = functional.embedding(classes + self.box_offsets, self.box_table).sum(1)
        patches = patches + encoder.vit.embeddings.patch_embeddings.projection.bias
        return embedded_patch_tokens(encoder.vit, patches.view(boxes.shape[0], -1, patches.shape[-1]))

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
