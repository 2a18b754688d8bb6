"""Checkpoint folders: model.safetensors, config.json, tokenizer.json, vocab.json (never pickle).

``read_checkpoint`` reads all but the weights without torch (the onnxruntime planner's loader); the functions
that touch the weights import torch where they run."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tokenizers import Tokenizer

from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.model.config import HAPFIConfig
from hapfi_ros.vocab import vocabulary

if TYPE_CHECKING:
    from hapfi_ros.model.hapfi import HAPFI

WEIGHTS, CONFIG, TOKENIZER, VOCAB = "model.safetensors", "config.json", "tokenizer.json", "vocab.json"
CHECKPOINT_FILES: tuple[str, ...] = (WEIGHTS, CONFIG, TOKENIZER, VOCAB)


class CheckpointError(InvalidInput):
    """A checkpoint folder that cannot be loaded; the message names the folder and what is wrong."""


def save_checkpoint(folder: str | Path, model: HAPFI, tokenizer: Tokenizer,
                    metadata: dict[str, Any] | None = None) -> None:
    """Write the four checkpoint files into ``folder`` (created if needed); the folder loads on its own
    (a pretrained ViT it started from is named in the metadata only). The training-only task heads are left
    out: the checkpoint is the planner without them (their loss weight is named in the metadata only)."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {name: tensor.detach().cpu().contiguous() for name, tensor in model.state_dict().items()
               if not name.startswith("task_heads.")}
    save_file(tensors, folder / WEIGHTS)
    metadata = dict(metadata or {})
    if model.config.pretrained_vit is not None:  # its weights are in model.safetensors: keep no path to it
        metadata["pretrained_vit"] = model.config.pretrained_vit
    if model.config.aux_task_weight:
        metadata["aux_task_weight"] = model.config.aux_task_weight
    config = {**model.config.to_dict(), "pretrained_vit": None, "aux_task_weight": 0.0, "metadata": metadata}
    (folder / CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    tokenizer.save(str(folder / TOKENIZER))
    (folder / VOCAB).write_text(json.dumps(vocabulary(), indent=1) + "\n")


def _read_json(path: Path, folder: Path) -> dict[str, Any]:
    return read_json_object(path.read_bytes(), f"checkpoint {folder}: {path.name}", CheckpointError)


def _shape_problems(loaded: dict[str, Any], expected: dict[str, Any]) -> list[str]:
    problems = []
    missing = sorted(set(expected) - set(loaded))
    unexpected = sorted(set(loaded) - set(expected))
    if missing:
        problems.append(f"{len(missing)} tensor(s) missing (first: {', '.join(missing[:3])})")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected tensor(s) (first: {', '.join(unexpected[:3])})")
    wrong = [f"{name} {tuple(loaded[name].shape)} instead of {tuple(tensor.shape)}"
             for name, tensor in expected.items() if name in loaded and loaded[name].shape != tensor.shape]
    if wrong:
        problems.append(f"{len(wrong)} tensor(s) of the wrong shape (first: {'; '.join(wrong[:3])})")
    return problems


def read_checkpoint(folder: str | Path) -> tuple[HAPFIConfig, Tokenizer, dict[str, Any]]:
    """(config, tokenizer, metadata) of a folder written by save_checkpoint, checked as ``load_checkpoint``
    checks them, without reading the weights (no torch)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(f"checkpoint {folder} is not a folder; give the folder that holds "
                              f"{', '.join(CHECKPOINT_FILES)}")
    missing = [name for name in CHECKPOINT_FILES if not (folder / name).is_file()]
    if missing:
        raise CheckpointError(f"checkpoint {folder} is missing {', '.join(missing)} "
                              f"(a checkpoint holds {', '.join(CHECKPOINT_FILES)})")
    if _read_json(folder / VOCAB, folder) != vocabulary():
        raise CheckpointError(f"checkpoint {folder}: vocab.json does not match hapfi_ros.vocab (the model was "
                              "trained with other action/object/receptacle lists); retrain it with this version")
    config_data = _read_json(folder / CONFIG, folder)
    metadata = config_data.pop("metadata", {})
    if not isinstance(metadata, dict):
        raise CheckpointError(f"checkpoint {folder}: config.json 'metadata' must be a JSON object")
    try:
        config = HAPFIConfig.from_dict(config_data)
    except InvalidInput as error:
        raise CheckpointError(f"checkpoint {folder}: config.json: {error}") from None
    try:
        tokenizer = Tokenizer.from_file(str(folder / TOKENIZER))
    except Exception as error:  # tokenizers raises a bare Exception for unreadable files
        raise CheckpointError(f"checkpoint {folder}: tokenizer.json cannot be read ({error})") from None
    if tokenizer.get_vocab_size() != config.text_vocab_size:
        raise CheckpointError(f"checkpoint {folder}: tokenizer.json has {tokenizer.get_vocab_size()} tokens but "
                              f"config.json says text_vocab_size {config.text_vocab_size}")
    return config, tokenizer, metadata


def load_checkpoint(folder: str | Path, device: str = "cpu") -> tuple[HAPFI, Tokenizer, dict[str, Any]]:
    """(model in eval mode on ``device``, tokenizer, metadata) from a folder written by save_checkpoint."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from hapfi_ros.model.hapfi import HAPFI

    config, tokenizer, metadata = read_checkpoint(folder)
    folder = Path(folder)
    try:
        tensors = load_file(folder / WEIGHTS)
    except (SafetensorError, OSError) as error:
        raise CheckpointError(f"checkpoint {folder}: model.safetensors cannot be read ({error})") from None
    model = HAPFI(config, load_pretrained=False)
    problems = _shape_problems(tensors, model.state_dict())
    if problems:
        raise CheckpointError(f"checkpoint {folder}: model.safetensors does not fit config.json: "
                              + "; ".join(problems))
    model.load_state_dict(tensors, strict=True)
    return model.to(device).eval(), tokenizer, metadata


def average_checkpoints(folders: list[str | Path], weights: list[float] | None = None
                        ) -> tuple[HAPFI, Tokenizer, dict[str, Any]]:
    """The weighted mean of the weights of checkpoints of one model (same config and tokenizer, e.g. runs
    fine-tuned from one start: a "model soup"); the metadata of the first, with what was averaged."""
    if len(folders) < 2:
        raise InvalidInput("averaging needs two checkpoints or more")
    weights = weights or [1.0 / len(folders)] * len(folders)
    if len(weights) != len(folders) or any(weight < 0 for weight in weights) or abs(sum(weights) - 1) > 1e-6:
        raise InvalidInput(f"give one non-negative weight per checkpoint, summing to 1 (got {weights})")
    loaded = [load_checkpoint(folder) for folder in folders]
    model, tokenizer, metadata = loaded[0]
    for folder, (other, other_tokenizer, _) in zip(folders[1:], loaded[1:], strict=True):
        if other.config.to_dict() != model.config.to_dict():
            raise InvalidInput(f"{folder} has another config than {folders[0]}: only one model's checkpoints average")
        if other_tokenizer.to_str() != tokenizer.to_str():
            raise InvalidInput(f"{folder} has another tokenizer than {folders[0]}")
    states = [other.state_dict() for other, _, _ in loaded]
    averaged = {name: sum(weight * state[name].double() for weight, state in zip(weights, states, strict=True))
                .to(value.dtype) if value.is_floating_point() else value for name, value in states[0].items()}
    model.load_state_dict(averaged)
    metadata = {**metadata, "averaged_from": [str(folder) for folder in folders], "averaged_weights": weights}
    return model, tokenizer, metadata
