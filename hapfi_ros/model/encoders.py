"""The encoders: RGB ViT (E^O), box ViT (E^B), stage-2 ViT on the fused grid, BERT (E^I, E^S) (``transformer``)."""

from __future__ import annotations

import contextlib
from pathlib import Path

import torch
import torch.nn.functional as functional
from torch import Tensor, nn

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import HAPFIConfig
from hapfi_ros.model.transformer import (
    VIT_SHAPE_FIELDS,
    Bert,
    BertLayer,
    BertSettings,
    ViT,
    ViTSettings,
    load_vit_folder,
)


def vit_settings(config: HAPFIConfig, layers: int, heads: int, mlp: int, image_size: int, patch_size: int,
                 channels: int, dropout: float | None = None, width: int | None = None) -> ViTSettings:
    """A ViT of the vision width (or ``width``); ``dropout`` (hidden and attention) defaults to the config's two."""
    hidden_dropout = config.dropout if dropout is None else dropout
    attention_dropout = config.attention_dropout_rate if dropout is None else dropout
    return ViTSettings(hidden_size=width or config.vision_width, num_hidden_layers=layers, num_attention_heads=heads,
                       intermediate_size=mlp, image_size=image_size, patch_size=patch_size, num_channels=channels,
                       hidden_dropout_prob=hidden_dropout, attention_probs_dropout_prob=attention_dropout)


def bert_settings(config: HAPFIConfig) -> BertSettings:
    return BertSettings(vocab_size=config.text_vocab_size, hidden_size=config.text_width,
                        num_hidden_layers=config.text_layers, num_attention_heads=config.text_heads,
                        intermediate_size=config.text_mlp, max_position_embeddings=config.max_text_tokens,
                        hidden_dropout_prob=config.dropout, attention_probs_dropout_prob=config.attention_dropout_rate)


def patch_tokens(vit: ViT, pixels: Tensor) -> Tensor:
    """ViT output without the [CLS] token: (N, C, H, W) -> (N, P, D)."""
    return vit(pixels)[:, 1:]


def embedded_patch_tokens(vit: ViT, patches: Tensor) -> Tensor:
    """``patch_tokens`` from the patch embeddings (the projection's output) instead of the pixels:
    (N, P, D) -> (N, P, D)."""
    return vit.encode_patches(patches)[:, 1:]


class PatchTableSum(torch.autograd.Function):
    """Each patch's sum over its pixel positions q of table[q, class at q]: (Q, C, D), (M, Q) -> (M, D).

    The forward is embedding_bag's gather; the backward adds the patches of one class throughout (most
    patches: background or inside one box) once per class, and scatters the others position by position,
    several times faster on CPU than embedding_bag's own backward, which sorts all M * Q indices.
    """

    @staticmethod
    def forward(ctx, table: Tensor, classes: Tensor) -> Tensor:
        # table (Q, C, D) float, classes (M, Q) int64 in 0..C-1 -> (M, D)
        positions, n_classes, width = table.shape
        ctx.save_for_backward(classes)
        ctx.table_shape = table.shape
        offsets = torch.arange(positions, device=classes.device) * n_classes
        return functional.embedding_bag(classes + offsets, table.reshape(positions * n_classes, width), mode="sum")

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        # grad (M, D) -> table grad (Q, C, D)
        (classes,) = ctx.saved_tensors
        positions, n_classes, width = ctx.table_shape
        uniform = (classes == classes[:, :1]).all(1)                                # (M,) one class throughout
        per_class = grad.new_zeros(n_classes, width).index_add_(0, classes[uniform, 0], grad[uniform])
        table_grad = per_class.expand(positions, n_classes, width).clone()
        mixed = ~uniform
        mixed_grad = grad[mixed]
        for position, column in enumerate(classes[mixed].t().contiguous()):
            table_grad[position].index_add_(0, column, mixed_grad)
        return table_grad, None


class RGBEncoder(nn.Module):
    """O_k -> E^O: a ViT, from a local pretrained folder when given, else from scratch."""

    def __init__(self, config: HAPFIConfig, load_pretrained: bool = True):
        super().__init__()
        wanted = vit_settings(config, config.rgb_layers, config.rgb_heads, config.rgb_mlp, config.image_size,
                              config.patch_size, 3, dropout=0.0 if config.freeze_rgb else None)
        if config.pretrained_vit is not None and load_pretrained:
            self.vit = self._pretrained(Path(config.pretrained_vit), wanted)
        else:
            self.vit = ViT(wanted)
        self.frozen = config.freeze_rgb
        if self.frozen:
            self.vit.requires_grad_(False)

    @staticmethod
    def _pretrained(folder: Path, wanted: ViTSettings) -> ViT:
        vit = load_vit_folder(folder, wanted.hidden_dropout_prob, wanted.attention_probs_dropout_prob)
        wrong = [f"{name} {getattr(vit.config, name)} (config wants {getattr(wanted, name)})"
                 for name in VIT_SHAPE_FIELDS if getattr(vit.config, name) != getattr(wanted, name)]
        if wrong:
            raise InvalidInput(f"pretrained_vit {folder} does not match the model config: {', '.join(wrong)}")
        return vit

    def train(self, mode: bool = True) -> RGBEncoder:
        """A frozen encoder stays in eval mode."""
        return super().train(mode and not self.frozen)

    def forward(self, rgb: Tensor) -> Tensor:
        # rgb (N, 3, S, S) in [0, 1] -> (N, P, Dv); normalised to [-1, 1] as ViT checkpoints expect
        with torch.no_grad() if self.frozen else contextlib.nullcontext():
            return patch_tokens(self.vit, rgb * 2.0 - 1.0)


class BoxEncoder(nn.Module):
    """B_k -> E^B: class ids embedded per pixel, then a ViT from scratch.

    Both the class embedding and the ViT's patch projection (a p x p conv of stride p) are linear, so a
    patch's embedding is a sum over its p * p pixel positions q of table[q, class at q], the table being the
    conv weight contracted with the class embedding: the same output, a fraction of the work (``embed_patches``).
    """

    def __init__(self, config: HAPFIConfig):
        super().__init__()
        self.n_classes = config.n_box_classes
        self.class_embedding = nn.Embedding(config.n_box_classes, config.box_class_dim)
        self.vit = ViT(vit_settings(config, config.box_layers, config.box_heads, config.box_mlp,
                                    config.image_size, config.patch_size, config.box_class_dim))
        self._table: tuple[tuple, Tensor] | None = None  # (weights' identity and versions, table) without autograd

    def forward(self, boxes: Tensor) -> Tensor:
        # boxes (N, S, S) int64 class ids -> (N, P, Dv)
        if boxes.numel() and (int(boxes.min()) < 0 or int(boxes.max()) >= self.n_classes):
            raise InvalidInput(f"box class ids must lie in 0..{self.n_classes - 1}")
        return embedded_patch_tokens(self.vit, self.embed_patches(boxes))

    def embed_patches(self, boxes: Tensor) -> Tensor:
        """The ViT's patch embeddings of the class-embedded pixels, in float32: (N, S, S) -> (N, P, Dv)."""
        projection = self.vit.embeddings.patch_embeddings.projection                  # Conv2d(K, Dv, p, stride p)
        classes = self.patch_classes(boxes)
        with torch.autocast(boxes.device.type, enabled=False):
            patches = PatchTableSum.apply(self.patch_table(), classes) + projection.bias  # (N * P, Dv)
        return patches.view(boxes.shape[0], -1, patches.shape[-1])

    def patch_classes(self, boxes: Tensor) -> Tensor:
        """(N, S, S) -> (N * P, p * p): the classes of each patch's pixels, q = row * p + column within the patch."""
        size, patch = self.vit.config.image_size, self.vit.config.patch_size
        if boxes.shape[1:] != (size, size):
            raise InvalidInput(f"box images must be {size}x{size}, got {tuple(boxes.shape[1:])}")
        count, cells = boxes.shape[0], size // patch
        return (boxes.view(count, cells, patch, cells, patch).transpose(2, 3)
                .reshape(count * cells * cells, patch * patch))

    def patch_table(self) -> Tensor:
        """The patch projection's weight contracted with the class embedding, (p * p, classes, Dv) float32.
        It depends on the weights alone: without autograd it is computed once and kept until they change."""
        weight, embedding = self.vit.embeddings.patch_embeddings.projection.weight, self.class_embedding.weight
        tracked = torch.is_grad_enabled() and (weight.requires_grad or embedding.requires_grad)
        key = (weight.data_ptr(), weight._version, embedding.data_ptr(), embedding._version)
        if not tracked and self._table is not None and self._table[0] == key:
            return self._table[1]
        table = torch.einsum("dkq,ck->qcd", weight.flatten(2), embedding)             # (p * p, classes, Dv)
        if tracked:
            self._table = None
            return table
        table = table.contiguous()
        self._table = (key, table)
        return table


class GridEncoder(nn.Module):
    """Stage-2 ViT: the fused visual tokens, as a 14x14 grid of (2)Dv channels, one patch per cell."""

    def __init__(self, config: HAPFIConfig, channels: int):
        super().__init__()
        self.vit = ViT(vit_settings(config, config.stage2_layers, config.stage2_heads, config.stage2_mlp,
                                    config.grid_size, 1, channels))

    def forward(self, tokens: Tensor) -> Tensor:
        # tokens (B, P, C) -> (B, P, Dv); the 1x1 patch conv over the 14x14 grid is a linear map per token
        projection = self.vit.embeddings.patch_embeddings.projection                  # Conv2d(C, Dv, 1)
        patches = functional.linear(tokens, projection.weight.flatten(1), projection.bias)
        return embedded_patch_tokens(self.vit, patches)


class TextEncoder(nn.Module):
    """BERT from scratch: token ids -> contextual embeddings, padding set to zero."""

    def __init__(self, config: HAPFIConfig):
        super().__init__()
        if config.text_vocab_size <= 0:
            raise InvalidInput("text_vocab_size is not set: give the tokenizer's tokenizer.get_vocab_size()")
        self.max_tokens = config.max_text_tokens
        self.bert = Bert(bert_settings(config))

    def forward(self, ids: Tensor, mask: Tensor) -> Tensor:
        # ids (B, T) int64, mask (B, T) bool -> (B, T, Dt)
        if ids.shape[1] > self.max_tokens:
            raise InvalidInput(f"{ids.shape[1]} text tokens is more than the model's {self.max_tokens}")
        hidden = self.bert(ids, mask)
        return hidden * mask.unsqueeze(-1)


class TextLayer(nn.Module):
    """The single BERT layer of stage 2, with a padding mask."""

    def __init__(self, config: HAPFIConfig):
        super().__init__()
        self.layer = BertLayer(bert_settings(config))

    def forward(self, text: Tensor, mask: Tensor) -> Tensor:
        # text (B, T, Dt), mask (B, T) bool -> (B, T, Dt)
        additive = torch.zeros(mask.shape, dtype=text.dtype, device=text.device)
        additive = additive.masked_fill(~mask, torch.finfo(text.dtype).min)[:, None, None, :]
        return self.layer(text, additive)
