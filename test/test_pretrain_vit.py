"""ViT pretraining on rendered frames: labels, hold-out accuracies, a folder RGBEncoder loads."""

import json

import pytest
import torch

from hapfi_ros.errors import InvalidInput
from hapfi_ros.training.pretrain_vit import LABELS, PretrainOptions, pretrain_vit

from .conftest import FIXTURE_ALFRED

TINY_VIT = {"image_size": 28, "patch_size": 2, "vision_width": 16, "rgb_layers": 1, "rgb_heads": 2, "rgb_mlp": 32}


def test_pretraining_writes_a_vit_folder_with_its_label_accuracies(tmp_path) -> None:
    from hapfi_ros.model.config import preset_config
    from hapfi_ros.model.encoders import RGBEncoder

    out = tmp_path / "vit"
    summary = pretrain_vit(PretrainOptions(alfred_dir=str(FIXTURE_ALFRED), out=str(out), episodes=3,
                                           holdout_episodes=2, epochs=2, batch_size=16, holdout_fraction=0.3,
                                           overrides=json.dumps(TINY_VIT), progress=False))
    accuracies = summary["holdout"]
    assert {"patch_classes", "in_view_f1", "place", "held", "place_open", "place_on"} <= set(accuracies)
    assert all(0.0 <= value <= 100.0 for value in accuracies.values())
    assert summary["train_frames"] > 0 and summary["holdout_frames"] > 0 and set(LABELS) >= {"place", "held"}
    assert len((out / "pretrain_log.jsonl").read_text().splitlines()) == 2
    config = preset_config("small", "full", text_vocab_size=10, pretrained_vit=str(out), freeze_rgb=True, **TINY_VIT)
    encoder = RGBEncoder(config)
    assert encoder(torch.rand(2, 3, 28, 28)).shape == (2, 196, 16)


def test_pretraining_without_a_holdout_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(InvalidInput, match="hold-out"):
        pretrain_vit(PretrainOptions(alfred_dir=str(FIXTURE_ALFRED), out=str(tmp_path / "vit"), holdout_fraction=0.0,
                                     overrides=json.dumps(TINY_VIT), progress=False))
