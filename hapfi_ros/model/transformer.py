"""The transformer encoders in plain torch: a ViT (HAPFI's RGB, box, stage-2 and frame-check encoders) and a BERT
(instruction and sub-goal text, the stage-2 text layer).

Parameter names are those of Hugging Face transformers' ``ViTModel``, ``BertModel`` and ``BertLayer`` (5.x), so
every checkpoint saved while the encoders were those classes loads unchanged, and ``load_vit_folder`` reads their
``save_pretrained`` folders (``models/vit-synth``), which ``save_vit_folder`` writes. Each layer does the same
operations in the same order (SDPA attention, exact GELU, LayerNorm eps 1e-12) and a fresh model draws its weights
as they did, so outputs, gradients and seeded initialisations are the same bit for bit; what is gone is their
import (about 3 s of every process start) and their per-call dispatch.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import torch
import torch.nn.functional as functional
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from hapfi_ros.errors import InvalidInput

LAYER_NORM_EPS = 1e-12
INIT_STD = 0.02  # weights ~ N(0, 0.02), as transformers initialises these models


@dataclass
class ViTSettings:
    """A ViT's shape and dropout (transformers' ``ViTConfig`` field names, as its folders' config.json)."""

    hidden_size: int
    num_hidden_layers: int
    num_attention_heads: int
    intermediate_size: int
    image_size: int
    patch_size: int
    num_channels: int
    hidden_dropout_prob: float = 0.0
    attention_probs_dropout_prob: float = 0.0


@dataclass
class BertSettings:
    """A BERT's shape and dropout (transformers' ``BertConfig`` field names)."""

    vocab_size: int
    hidden_size: int
    num_hidden_layers: int
    num_attention_heads: int
    intermediate_size: int
    max_position_embeddings: int
    hidden_dropout_prob: float = 0.0
    attention_probs_dropout_prob: float = 0.0
    pad_token_id: int = 0
    type_vocab_size: int = 2


def attention(query: Tensor, key: Tensor, value: Tensor, mask: Tensor | None, dropout: float) -> Tensor:
    """Scaled dot-product attention: (B, heads, T, d) each -> (B, T, heads * d). ``mask``: None, bool (True =
    attend) or additive, broadcast to (B, heads, T, T). Run in float32 when given bfloat16 or float16 on CPU,
    where torch's low-precision SDPA kernels (flash backward) take about twice the float32 time."""
    batch, _, tokens, head_dim = query.shape
    if query.device.type == "cpu" and query.dtype != torch.float32:
        if mask is not None and mask.is_floating_point():
            mask = mask.float()
        with torch.autocast("cpu", enabled=False):
            output = functional.scaled_dot_product_attention(query.float(), key.float(), value.float(),
                                                             attn_mask=mask, dropout_p=dropout,
                                                             scale=head_dim ** -0.5).to(query.dtype)
    else:
        output = functional.scaled_dot_product_attention(query, key, value, attn_mask=mask, dropout_p=dropout,
                                                         scale=head_dim ** -0.5)
    return output.transpose(1, 2).reshape(batch, tokens, -1)


def _split_heads(x: Tensor, heads: int) -> Tensor:
    # (B, T, heads * d) -> (B, heads, T, d)
    return x.view(x.shape[0], x.shape[1], heads, -1).transpose(1, 2)


def initialise(module: nn.Module) -> None:
    """transformers' initialisation of these models, in its order (children before their parent), so that a seed
    draws the weights it drew there: linear and conv weights and embeddings N(0, 0.02) (the padding row zero),
    biases zero, LayerNorms one and zero; ViT's positions, then its [CLS], truncated N(0, 0.02)."""
    module.apply(_initialise_part)


def _initialise_part(part: nn.Module) -> None:
    if isinstance(part, (nn.Linear, nn.Conv2d)):
        nn.init.normal_(part.weight, std=INIT_STD)
        nn.init.zeros_(part.bias)
    elif isinstance(part, nn.Embedding):
        nn.init.normal_(part.weight, std=INIT_STD)
        if part.padding_idx is not None:
            nn.init.zeros_(part.weight[part.padding_idx])
    elif isinstance(part, nn.LayerNorm):
        nn.init.ones_(part.weight)
        nn.init.zeros_(part.bias)
    elif isinstance(part, ViTEmbeddings):
        nn.init.trunc_normal_(part.position_embeddings, std=INIT_STD)
        nn.init.trunc_normal_(part.cls_token, std=INIT_STD)


# --- ViT ---------------------------------------------------------------------------------------------------------

class PatchEmbeddings(nn.Module):
    """Image -> patch tokens: a p x p convolution of stride p. (N, C, S, S) -> (N, P, D)."""

    def __init__(self, settings: ViTSettings):
        super().__init__()
        self.num_patches = (settings.image_size // settings.patch_size) ** 2
        self.image_size = settings.image_size
        self.projection = nn.Conv2d(settings.num_channels, settings.hidden_size, kernel_size=settings.patch_size,
                                    stride=settings.patch_size)

    def forward(self, pixels: Tensor) -> Tensor:
        if pixels.shape[1:] != (self.projection.in_channels, self.image_size, self.image_size):
            raise InvalidInput(f"the ViT takes {self.projection.in_channels}x{self.image_size}x{self.image_size} "
                               f"images, got {'x'.join(map(str, pixels.shape[1:]))}")
        return self.projection(pixels).flatten(2).transpose(1, 2)


class ViTEmbeddings(nn.Module):
    """[CLS] token and learned positions around the patch embeddings."""

    def __init__(self, settings: ViTSettings):
        super().__init__()
        # drawn as transformers draws them before its initialisation (which draws them again), for equal seeds
        self.cls_token = nn.Parameter(torch.randn(1, 1, settings.hidden_size))
        self.patch_embeddings = PatchEmbeddings(settings)
        self.position_embeddings = nn.Parameter(torch.randn(1, self.patch_embeddings.num_patches + 1,
                                                           settings.hidden_size))
        self.dropout = nn.Dropout(settings.hidden_dropout_prob)

    def forward(self, patches: Tensor) -> Tensor:
        # patches (N, P, D) -> (N, 1 + P, D)
        tokens = torch.cat([self.cls_token.expand(patches.shape[0], -1, -1), patches], dim=1)
        return self.dropout(tokens + self.position_embeddings)


class ViTAttention(nn.Module):
    """Multi-head self-attention, no mask."""

    def __init__(self, settings: ViTSettings):
        super().__init__()
        width = settings.hidden_size
        self.heads, self.attention_dropout = settings.num_attention_heads, settings.attention_probs_dropout_prob
        self.q_proj, self.k_proj = nn.Linear(width, width), nn.Linear(width, width)
        self.v_proj, self.o_proj = nn.Linear(width, width), nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:
        # x (N, T, D) -> (N, T, D)
        query, key, value = (_split_heads(projection(x), self.heads)
                             for projection in (self.q_proj, self.k_proj, self.v_proj))
        return self.o_proj(attention(query, key, value, None, self.attention_dropout if self.training else 0.0))


class ViTMLP(nn.Module):
    """Linear, GELU, linear."""

    def __init__(self, settings: ViTSettings):
        super().__init__()
        self.fc1 = nn.Linear(settings.hidden_size, settings.intermediate_size)
        self.fc2 = nn.Linear(settings.intermediate_size, settings.hidden_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(functional.gelu(self.fc1(x)))


class ViTLayer(nn.Module):
    """Pre-LayerNorm transformer layer."""

    def __init__(self, settings: ViTSettings):
        super().__init__()
        self.attention = ViTAttention(settings)
        self.layernorm_before = nn.LayerNorm(settings.hidden_size, eps=LAYER_NORM_EPS)
        self.layernorm_after = nn.LayerNorm(settings.hidden_size, eps=LAYER_NORM_EPS)
        self.mlp = ViTMLP(settings)
        self.dropout = nn.Dropout(settings.hidden_dropout_prob)

    def forward(self, x: Tensor) -> Tensor:
        x = self.dropout(self.attention(self.layernorm_before(x))) + x
        return self.dropout(self.mlp(self.layernorm_after(x))) + x


class ViT(nn.Module):
    """Vision transformer: (N, C, S, S) pixels -> (N, 1 + P, D) tokens, [CLS] first, after the final LayerNorm."""

    def __init__(self, settings: ViTSettings):
        super().__init__()
        self.config = settings
        self.embeddings = ViTEmbeddings(settings)
        self.layers = nn.ModuleList([ViTLayer(settings) for _ in range(settings.num_hidden_layers)])
        self.layernorm = nn.LayerNorm(settings.hidden_size, eps=LAYER_NORM_EPS)
        initialise(self)

    def forward(self, pixels: Tensor) -> Tensor:
        projection = self.embeddings.patch_embeddings
        return self.encode_patches(projection(pixels.to(projection.projection.weight.dtype)))

    def encode_patches(self, patches: Tensor) -> Tensor:
        """From the patch embeddings (the projection's output) instead of the pixels: (N, P, D) -> (N, 1 + P, D)."""
        if patches.shape[1] != self.embeddings.patch_embeddings.num_patches:
            raise InvalidInput(f"{patches.shape[1]} patches where the ViT has "
                               f"{self.embeddings.patch_embeddings.num_patches}")
        hidden = self.embeddings(patches)
        for layer in self.layers:
            hidden = layer(hidden)
        return self.layernorm(hidden)


#: transformers' older ViT names (its ``save_pretrained`` folders, ``models/vit-synth``) -> this module's.
LEGACY_VIT_NAMES = (("encoder.layer.", "layers."), (".attention.attention.query.", ".attention.q_proj."),
                    (".attention.attention.key.", ".attention.k_proj."),
                    (".attention.attention.value.", ".attention.v_proj."),
                    (".attention.output.dense.", ".attention.o_proj."), (".intermediate.dense.", ".mlp.fc1."),
                    (".output.dense.", ".mlp.fc2."))
VIT_FOLDER_CONFIG = {"architectures": ["ViTModel"], "model_type": "vit", "hidden_act": "gelu", "qkv_bias": True,
                     "layer_norm_eps": LAYER_NORM_EPS, "initializer_range": INIT_STD}
#: The folder fields that change what a layer computes: a folder must have this module's.
LAYER_FIELDS = ("hidden_act", "qkv_bias", "layer_norm_eps")
#: The ViTSettings fields a folder fixes (the dropout is the model's).
VIT_SHAPE_FIELDS = tuple(field.name for field in fields(ViTSettings) if "dropout" not in field.name)


def _renamed_legacy_vit_name(name: str) -> str:
    for old, new in LEGACY_VIT_NAMES:
        name = name.replace(old, new)
    return name


def load_vit_folder(folder: Path, hidden_dropout: float = 0.0, attention_dropout: float = 0.0) -> ViT:
    """The ViT saved in ``folder`` (config.json and model.safetensors, as ``save_vit_folder`` or transformers'
    ``ViTModel.save_pretrained`` write them), with the dropout given."""
    for name in ("config.json", "model.safetensors"):
        if not (folder / name).is_file():
            raise InvalidInput(f"pretrained_vit {folder} is not a local ViT folder (no {name}); give a folder saved "
                               "by `hapfi pretrain-vit` (or ViTModel.save_pretrained), or none to train from scratch")
    saved = json.loads((folder / "config.json").read_text())
    other = [f"{name} {saved[name]!r} (this ViT: {value!r})" for name, value in VIT_FOLDER_CONFIG.items()
             if name in LAYER_FIELDS and name in saved and saved[name] != value]
    if other:
        raise InvalidInput(f"pretrained_vit {folder} is another kind of ViT: {', '.join(other)}")
    shape = {name: saved[name] for name in VIT_SHAPE_FIELDS}
    with torch.device("meta"):  # no weights drawn, as transformers' from_pretrained: the seed's draws stay the same
        vit = ViT(ViTSettings(**shape, hidden_dropout_prob=hidden_dropout,
                              attention_probs_dropout_prob=attention_dropout))
    saved_weights = load_file(folder / "model.safetensors")
    weights = {_renamed_legacy_vit_name(name): tensor for name, tensor in saved_weights.items()
               if not name.startswith("pooler.")}
    missing, unexpected = vit.load_state_dict(weights, strict=False, assign=True)
    if missing or unexpected:
        raise InvalidInput(f"pretrained_vit {folder} does not hold this ViT's weights: missing {missing[:3]}, "
                           f"unexpected {unexpected[:3]}")
    return vit


def save_vit_folder(vit: ViT, folder: Path) -> None:
    """Write ``vit`` as config.json and model.safetensors (``load_vit_folder``; transformers' ViTModel reads it too)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps({**VIT_FOLDER_CONFIG, **asdict(vit.config)}, indent=2) + "\n")
    save_file({name: tensor.contiguous() for name, tensor in vit.state_dict().items()}, folder / "model.safetensors",
              metadata={"format": "pt"})


# --- BERT --------------------------------------------------------------------------------------------------------

class BertEmbeddings(nn.Module):
    """Word, position and (all zero) token-type embeddings, LayerNorm, dropout."""

    def __init__(self, settings: BertSettings):
        super().__init__()
        width = settings.hidden_size
        self.word_embeddings = nn.Embedding(settings.vocab_size, width, padding_idx=settings.pad_token_id)
        self.position_embeddings = nn.Embedding(settings.max_position_embeddings, width)
        self.token_type_embeddings = nn.Embedding(settings.type_vocab_size, width)
        self.LayerNorm = nn.LayerNorm(width, eps=LAYER_NORM_EPS)
        self.dropout = nn.Dropout(settings.hidden_dropout_prob)

    def forward(self, ids: Tensor) -> Tensor:
        # ids (B, T) -> (B, T, D)
        hidden = self.word_embeddings(ids) + self.token_type_embeddings(torch.zeros_like(ids))
        positions = torch.arange(ids.shape[1], device=ids.device)[None]                 # (1, T)
        hidden = hidden + self.position_embeddings(positions)
        return self.dropout(self.LayerNorm(hidden))


class BertSelfAttention(nn.Module):
    """Multi-head self-attention under a mask (``BertLayer``'s)."""

    def __init__(self, settings: BertSettings):
        super().__init__()
        width = settings.hidden_size
        self.heads, self.attention_dropout = settings.num_attention_heads, settings.attention_probs_dropout_prob
        self.query, self.key, self.value = nn.Linear(width, width), nn.Linear(width, width), nn.Linear(width, width)

    def forward(self, x: Tensor, mask: Tensor | None) -> Tensor:
        query, key, value = (_split_heads(projection(x), self.heads)
                             for projection in (self.query, self.key, self.value))
        return attention(query, key, value, mask, self.attention_dropout if self.training else 0.0)


class BertResidual(nn.Module):
    """Linear, dropout, then LayerNorm of the sum with the residual (post-LayerNorm)."""

    def __init__(self, width_in: int, width: int, dropout: float):
        super().__init__()
        self.dense = nn.Linear(width_in, width)
        self.LayerNorm = nn.LayerNorm(width, eps=LAYER_NORM_EPS)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, residual: Tensor) -> Tensor:
        return self.LayerNorm(self.dropout(self.dense(x)) + residual)


class BertAttention(nn.Module):
    """Self-attention, then ``BertResidual`` around it."""

    def __init__(self, settings: BertSettings):
        super().__init__()
        self.self = BertSelfAttention(settings)
        self.output = BertResidual(settings.hidden_size, settings.hidden_size, settings.hidden_dropout_prob)

    def forward(self, x: Tensor, mask: Tensor | None) -> Tensor:
        return self.output(self.self(x, mask), x)


class BertIntermediate(nn.Module):
    """Linear to the MLP width, GELU."""

    def __init__(self, settings: BertSettings):
        super().__init__()
        self.dense = nn.Linear(settings.hidden_size, settings.intermediate_size)

    def forward(self, x: Tensor) -> Tensor:
        return functional.gelu(self.dense(x))


class BertLayer(nn.Module):
    """Post-LayerNorm transformer layer. ``mask``: None, bool (B, 1, T, T) with True = attend, or additive."""

    def __init__(self, settings: BertSettings):
        super().__init__()
        self.config = settings
        self.attention = BertAttention(settings)
        self.intermediate = BertIntermediate(settings)
        self.output = BertResidual(settings.intermediate_size, settings.hidden_size, settings.hidden_dropout_prob)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        x = self.attention(x, mask)
        return self.output(self.intermediate(x), x)


class BertEncoder(nn.Module):
    """The layers, under transformers' module path (``encoder.layer.N``) so that the parameter names stay; ``Bert``
    runs them."""

    def __init__(self, settings: BertSettings):
        super().__init__()
        self.layer = nn.ModuleList([BertLayer(settings) for _ in range(settings.num_hidden_layers)])


class Bert(nn.Module):
    """BERT without pooler: ids (B, T) and a padding mask (B, T) bool -> (B, T, D)."""

    def __init__(self, settings: BertSettings):
        super().__init__()
        self.config = settings
        self.embeddings = BertEmbeddings(settings)
        self.encoder = BertEncoder(settings)
        initialise(self)

    def forward(self, ids: Tensor, mask: Tensor) -> Tensor:
        hidden = self.embeddings(ids)
        attend = padding_attention_mask(mask)
        for layer in self.encoder.layer:
            hidden = layer(hidden, attend)
        return hidden


def padding_attention_mask(mask: Tensor) -> Tensor | None:
    """(B, T) bool -> (B, 1, T, T) bool, True where a token may attend; None when nothing is padded (SDPA's
    fused kernel then runs without a mask), except while traced or compiled, where it is always built."""
    mask = mask.bool()
    tracing = torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.compiler.is_exporting()
    if not tracing and bool(mask.all()):
        return None
    tokens = mask.shape[1]
    return mask[:, None, None, :].expand(-1, 1, tokens, -1).contiguous()  # materialised, as transformers builds it
