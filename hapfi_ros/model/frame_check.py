"""The frame check: whether a camera frame shows what its detections say, so that a frame unlike the training
frames (another camera, another scene, noise) is read as no frame and the row falls back on its detections and
sub-goal history (issue 27: a planner is never worse for looking)."""

from __future__ import annotations

import torch
import torch.nn.functional as functional
from torch import Tensor, nn

from hapfi_ros.model.config import FRAME_CHECK_HEADS, HAPFIConfig
from hapfi_ros.model.encoders import embedded_patch_tokens, vit_settings
from hapfi_ros.model.transformer import ViT


class FrameCheck(nn.Module):
    """E^O of a frame and its box mask -> a consistency logit; frames below the config's threshold become the
    black frame's E^O (the frame dropout's ``blank``, which the row was trained to read as no frame).

    Each patch token is E^O's token projected to ``frame_check_width`` (the ViT's 1x1 patch projection over the
    14x14 grid, as ``GridEncoder``) plus an embedding of the detected class at the patch's centre; a one-layer ViT
    over them, mean-pooled, gives the logit. It is fitted after the row
    (``hapfi frame-check``), on own frames against another episode's, the RGB encoder frozen.
    """

    def __init__(self, config: HAPFIConfig):
        super().__init__()
        width = config.frame_check_width
        self.patch = config.patch_size
        self.classes = nn.Embedding(config.n_box_classes, width)
        self.vit = ViT(vit_settings(config, 1, FRAME_CHECK_HEADS, 2 * width, config.grid_size, 1,
                                    config.vision_width, 0.0, width))
        self.out = nn.Linear(width, 1)
        self.config = config  # the model's own: its frame_check_threshold is the check's
        #: E^O of a black frame (P, Dv), set when the check is fitted.
        self.register_buffer("blank", torch.zeros(config.num_patches, config.vision_width))

    def score(self, rgb_embedding: Tensor, boxes: Tensor) -> Tensor:
        # rgb_embedding (N, P, Dv), boxes (N, S, S) int64 -> (N,) logit: high = the frame shows the detections
        centre = self.patch // 2
        classes = boxes[:, centre::self.patch, centre::self.patch].flatten(1)           # (N, P)
        projection = self.vit.embeddings.patch_embeddings.projection                  # Conv2d(Dv, width, 1)
        patches = functional.linear(rgb_embedding.float(), projection.weight.flatten(1), projection.bias)
        patches = patches + self.classes(classes)                                     # (N, P, width)
        return self.out(embedded_patch_tokens(self.vit, patches).mean(1)).squeeze(-1)

    def forward(self, rgb_embedding: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor]:
        """(E^O with every frame that fails the check replaced by the black frame's (N, P, Dv), which frames
        passed (N,) bool)."""
        passed = self.score(rgb_embedding, boxes) >= self.config.frame_check_threshold
        return torch.where(passed[:, None, None], rgb_embedding.float(), self.blank), passed

