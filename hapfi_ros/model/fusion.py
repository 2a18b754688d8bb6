"""Mutually Attentive Fusion: GLIP's bidirectional vision-language attention (paper eqs. 1-5)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

LOGIT_CLAMP = 50_000.0  # keeps the shared logits finite in half precision, as GLIP


class BiAttention(nn.Module):
    """One logit matrix A = (V W_q)(L W_k)^T / sqrt(d) attends both ways.

    Vision side: softmax of A over language tokens times L W_v^L, projected to the vision width.
    Language side: softmax of A^T over visual tokens times V W_v^V, projected to the text width.
    Padded tokens are masked on both sides.
    """

    def __init__(self, vision_width: int, text_width: int, width: int, heads: int, dropout: float):
        super().__init__()
        self.heads, self.head_dim = heads, width // heads
        self.scale = self.head_dim ** -0.5
        self.vision_query = nn.Linear(vision_width, width)
        self.text_key = nn.Linear(text_width, width)
        self.vision_value = nn.Linear(vision_width, width)
        self.text_value = nn.Linear(text_width, width)
        self.vision_out = nn.Linear(width, vision_width)
        self.text_out = nn.Linear(width, text_width)
        self.dropout = nn.Dropout(dropout)
        for layer in (self.vision_query, self.text_key, self.vision_value, self.text_value,
                      self.vision_out, self.text_out):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)

    def _split(self, x: Tensor) -> Tensor:
        # (B, N, width) -> (B, heads, N, head_dim)
        return x.view(x.shape[0], x.shape[1], self.heads, self.head_dim).transpose(1, 2)

    def _merge(self, x: Tensor) -> Tensor:
        # (B, heads, N, head_dim) -> (B, N, width)
        return x.transpose(1, 2).reshape(x.shape[0], x.shape[2], self.heads * self.head_dim)

    def forward(self, vision: Tensor, text: Tensor, vision_mask: Tensor | None,
                text_mask: Tensor | None) -> tuple[Tensor, Tensor]:
        # vision (B, Nv, Dv), text (B, Nl, Dt); masks (B, N) bool, True = a real token
        query = self._split(self.vision_query(vision)) * self.scale   # (B, h, Nv, d)
        key = self._split(self.text_key(text))                         # (B, h, Nl, d)
        logits = (query @ key.transpose(-1, -2)).clamp(-LOGIT_CLAMP, LOGIT_CLAMP)  # (B, h, Nv, Nl)
        logits_t = logits.transpose(-1, -2)                            # (B, h, Nl, Nv)
        if text_mask is not None:
            logits = logits.masked_fill(~text_mask[:, None, None, :], float("-inf"))
        if vision_mask is not None:
            logits_t = logits_t.masked_fill(~vision_mask[:, None, None, :], float("-inf"))
        vision_probs = self.dropout(torch.softmax(logits, dim=-1))   # softmax subtracts the row maximum itself
        text_probs = self.dropout(torch.softmax(logits_t, dim=-1))
        to_vision = self._merge(vision_probs @ self._split(self.text_value(text)))    # (B, Nv, width)
        to_text = self._merge(text_probs @ self._split(self.vision_value(vision)))    # (B, Nl, width)
        return self.vision_out(to_vision), self.text_out(to_text)


class FusionBlock(nn.Module):
    """Pre-LayerNorm per side, bidirectional attention, residual scaled by a per-channel gamma.

    The paper writes V_f1 = v*_L W_p^L + V: the residual is the block's input (GLIP adds it to the
    normalised tensor instead; we follow the paper and the usual pre-norm form).
    """

    def __init__(self, vision_width: int, text_width: int, width: int, heads: int, dropout: float,
                 layer_scale: float):
        super().__init__()
        self.vision_norm = nn.LayerNorm(vision_width)
        self.text_norm = nn.LayerNorm(text_width)
        self.attention = BiAttention(vision_width, text_width, width, heads, dropout)
        self.vision_gamma = nn.Parameter(torch.full((vision_width,), layer_scale))
        self.text_gamma = nn.Parameter(torch.full((text_width,), layer_scale))

    def forward(self, vision: Tensor, text: Tensor, vision_mask: Tensor | None = None,
                text_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        # vision (B, Nv, Dv), text (B, Nl, Dt) -> same shapes
        delta_vision, delta_text = self.attention(self.vision_norm(vision), self.text_norm(text),
                                                  vision_mask, text_mask)
        return vision + self.vision_gamma * delta_vision, text + self.text_gamma * delta_text
