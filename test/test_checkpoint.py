"""Checkpoint folders: round trip and clear errors for every way a folder can be wrong."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.checkpoint import CHECKPOINT_FILES, CheckpointError, load_checkpoint, save_checkpoint
from hapfi_ros.model.heads import HEADS
from hapfi_ros.model.transformer import ViT, ViTSettings, save_vit_folder
from hapfi_ros.streaming import StreamingPlanner
from hapfi_ros.vocab import vocabulary

from .test_model import TEXTS, tiny_model, tiny_tokenizer
from .test_streaming import episode_frames

torch.set_num_threads(1)
PACKAGE = Path(__file__).resolve().parents[1] / "hapfi_ros"


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    tokenizer = tiny_tokenizer()
    folder = tmp_path_factory.mktemp("checkpoint") / "full"
    save_checkpoint(folder, tiny_model("full", tokenizer, seed=4), tokenizer,
                    {"epochs": 2, "navigate_target": "location"})
    return folder


def copy_of(saved: Path, tmp_path: Path) -> Path:
    folder = tmp_path / "copy"
    folder.mkdir()
    for name in CHECKPOINT_FILES:
        (folder / name).write_bytes((saved / name).read_bytes())
    return folder


def test_round_trip_gives_identical_predictions(saved):
    tokenizer = tiny_tokenizer()
    original = tiny_model("full", tokenizer, seed=4)
    model, loaded_tokenizer, metadata = load_checkpoint(saved)
    assert metadata == {"epochs": 2, "navigate_target": "location"}
    assert not model.training and model.config == original.config
    assert loaded_tokenizer.encode(TEXTS[0]).ids == tokenizer.encode(TEXTS[0]).ids
    assert sorted(p.name for p in saved.iterdir()) == sorted(CHECKPOINT_FILES)
    assert json.loads((saved / "vocab.json").read_text()) == vocabulary()
    images, detections = episode_frames(3)
    planners = [StreamingPlanner(original, tokenizer), StreamingPlanner(model, loaded_tokenizer)]
    for planner in planners:
        planner.reset(TEXTS[0])
    for image, frame in zip(images, detections, strict=True):
        before, after = (planner.step(image, frame) for planner in planners)
        assert before.subgoal == after.subgoal
        assert all(np.array_equal(before.logits[name], after.logits[name]) for name in HEADS)


def test_missing_file(saved, tmp_path):
    folder = copy_of(saved, tmp_path)
    (folder / "tokenizer.json").unlink()
    with pytest.raises(CheckpointError, match=r"copy is missing tokenizer\.json"):
        load_checkpoint(folder)
    with pytest.raises(CheckpointError, match="not a folder"):
        load_checkpoint(tmp_path / "nowhere")


def test_wrong_vocab(saved, tmp_path):
    folder = copy_of(saved, tmp_path)
    vocab = vocabulary()
    vocab["objects"] = vocab["objects"][:-1]
    (folder / "vocab.json").write_text(json.dumps(vocab))
    with pytest.raises(CheckpointError, match="vocab.json does not match"):
        load_checkpoint(folder)


def test_unknown_config_key_and_bad_json(saved, tmp_path):
    folder = copy_of(saved, tmp_path)
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**config, "colour": "blue"}))
    with pytest.raises(CheckpointError, match="unknown model config key.*colour"):
        load_checkpoint(folder)
    (folder / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="config.json is not valid JSON"):
        load_checkpoint(folder)


def test_wrong_tensor_shape_missing_and_unexpected_tensors(saved, tmp_path):
    folder = copy_of(saved, tmp_path)
    tensors = load_file(folder / "model.safetensors")
    name = "heads.object.net.6.weight"
    tensors[name] = torch.zeros(5, tensors[name].shape[1])
    del tensors["empty_history"]
    tensors["extra.weight"] = torch.zeros(2)
    save_file(tensors, folder / "model.safetensors")
    with pytest.raises(CheckpointError) as error:
        load_checkpoint(folder)
    message = str(error.value)
    assert "heads.object.net.6.weight (5, 32)" in message and "empty_history" in message
    assert "extra.weight" in message and str(folder) in message
    (folder / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="model.safetensors cannot be read"):
        load_checkpoint(folder)


def test_row_mismatch_between_config_and_weights(saved, tmp_path):
    folder = copy_of(saved, tmp_path)
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**config, "row": "lang"}))
    with pytest.raises(CheckpointError, match="unexpected tensor"):
        load_checkpoint(folder)


def test_checkpoint_error_is_invalid_input():
    assert issubclass(CheckpointError, InvalidInput)


def test_a_pretrained_vit_folder_is_not_needed_to_load(tmp_path):
    vit = ViT(ViTSettings(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                          image_size=28, patch_size=2, num_channels=3))
    save_vit_folder(vit, tmp_path / "vit")
    tokenizer = tiny_tokenizer()
    model = tiny_model("rgb-history", tokenizer, pretrained_vit=str(tmp_path / "vit"))
    save_checkpoint(tmp_path / "model", model, tokenizer)
    for path in (tmp_path / "vit").iterdir():
        path.unlink()
    loaded, _, metadata = load_checkpoint(tmp_path / "model")
    assert metadata == {"pretrained_vit": str(tmp_path / "vit")} and loaded.config.pretrained_vit is None
    assert torch.equal(loaded.rgb.vit.embeddings.patch_embeddings.projection.weight,
                       vit.embeddings.patch_embeddings.projection.weight)


def test_no_pickle_anywhere_in_model_code():
    sources = [PACKAGE / "streaming.py", *sorted((PACKAGE / "model").glob("*.py"))]
    for source in sources:
        text = source.read_text()
        assert "torch.load" not in text and "import pickle" not in text, source
