"""ViT pretraining on rendered frames: labels, hold-out accuracies, a folder RGBEncoder loads."""

import json

import pytest
import torch

from hapfi_ros.errors import InvalidInput
from hapfi_ros.training.pretrain_vit import LABELS, PretrainOptions, photometric_jitter, pretrain_vit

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
    assert summary["holdout_randomised"].keys() == accuracies.keys() and summary["randomised_train_episodes"] == 0
    log = [json.loads(line) for line in (out / "pretrain_log.jsonl").read_text().splitlines()]
    assert [record["epoch"] for record in log] == [1, 2] and all("holdout_randomised" in record for record in log)
    config = preset_config("small", "full", text_vocab_size=10, pretrained_vit=str(out), freeze_rgb=True, **TINY_VIT)
    encoder = RGBEncoder(config)
    assert encoder(torch.rand(2, 3, 28, 28)).shape == (2, 196, 16)


def test_pretraining_without_a_holdout_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(InvalidInput, match="hold-out"):
        pretrain_vit(PretrainOptions(alfred_dir=str(FIXTURE_ALFRED), out=str(tmp_path / "vit"), holdout_fraction=0.0,
                                     overrides=json.dumps(TINY_VIT), progress=False))


def test_randomised_augmented_pretraining_scores_plain_and_randomised_frames_and_probes_others(tmp_path) -> None:
    options = dict(alfred_dir=str(FIXTURE_ALFRED), episodes=4, holdout_episodes=2, epochs=1, batch_size=16,
                   holdout_fraction=0.3, overrides=json.dumps(TINY_VIT), progress=False)
    plain = pretrain_vit(PretrainOptions(out=str(tmp_path / "plain"), **options))
    summary = pretrain_vit(PretrainOptions(out=str(tmp_path / "mixed"), scene_style="mixed", augment=True,
                                           compare=(str(tmp_path / "plain"),), **options))
    assert summary["randomised_train_episodes"] == 2 and summary["train_frames"] == plain["train_frames"]
    assert summary["holdout_frames"] == plain["holdout_frames"]
    assert summary["holdout"] != summary["holdout_randomised"]  # the same labels on other frames
    comparison = summary["comparison"]
    assert list(comparison) == [str(tmp_path / "mixed"), str(tmp_path / "plain")]
    for scores in comparison.values():
        assert set(scores) == {"plain", "randomised"} and all(0.0 <= v <= 100.0 for v in scores["plain"].values())
    assert json.loads((tmp_path / "mixed" / "labels.json").read_text())["comparison"] == comparison
    with pytest.raises(InvalidInput, match="no ViT folder"):
        pretrain_vit(PretrainOptions(out=str(tmp_path / "x"), compare=(str(tmp_path / "none"),), **options))
    with pytest.raises(InvalidInput, match="unknown scene style"):
        pretrain_vit(PretrainOptions(out=str(tmp_path / "x"), scene_style="sepia", **options))


def test_photometric_jitter_changes_most_frames_per_draw_and_stays_in_range() -> None:
    rgb = torch.rand(64, 3, 8, 8)
    first = photometric_jitter(rgb, torch.Generator().manual_seed(1))
    assert torch.equal(first, photometric_jitter(rgb, torch.Generator().manual_seed(1)))
    assert not torch.equal(first, photometric_jitter(rgb, torch.Generator().manual_seed(2)))
    assert first.shape == rgb.shape and 0.0 <= float(first.min()) and float(first.max()) <= 1.0
    changed = (first - rgb).abs().flatten(1).amax(1) > 1e-6
    assert 32 < int(changed.sum()) < 64  # JITTER_SHARE of the frames, the rest as rendered
