"""HAPFI: History-Aware Planning based on Fused Information (the paper's Method section).

V = concat_channels(mean E_<n, E_n) with E_k = E^O_k + E^B_k per frame, L = E^I + E^S_<n,
two Mutually Attentive Fusion blocks around a stage-2 ViT (V) and BERT layer (L), then F =
concat(pool V_f2, pool L_f2) into three 3-layer MLP heads. Only the inputs of the configured
Table 1 row have modules; the language-only row has no V and so no fusion.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as functional
from torch import Tensor, nn

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import HAPFIConfig
from hapfi_ros.model.encoders import BoxEncoder, GridEncoder, RGBEncoder, TextEncoder, TextLayer
from hapfi_ros.model.frame_check import FrameCheck
from hapfi_ros.model.fusion import FusionBlock
from hapfi_ros.model.heads import HEADS, TASK_FIELDS
from hapfi_ros.model.transformer import initialise


class MLPHead(nn.Module):
    """Three-layer perceptron: F -> class logits."""

    def __init__(self, width: int, hidden: int, classes: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, hidden), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, classes))

    def forward(self, features: Tensor) -> Tensor:
        return self.net(features)


def _pad_tokens(x: Tensor, length: int) -> Tensor:
    """Right-pad dim 1 of (B, T, ...) with zeros (False for masks) to ``length``."""
    padding = [0, 0] * (x.dim() - 2) + [0, length - x.shape[1]]
    return functional.pad(x, padding)


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    # x (B, T, D), mask (B, T) bool -> (B, D)
    weights = mask.unsqueeze(-1).to(x.dtype)
    return (x * weights).sum(1) / weights.sum(1).clamp(min=1.0)


class HAPFI(nn.Module):
    """The planner: frames, instruction and sub-goal history -> logits of the next sub-goal's three parts."""

    def __init__(self, config: HAPFIConfig, load_pretrained: bool = True):
        """``load_pretrained=False`` builds the RGB ViT from ``config`` alone (weights come from a checkpoint)."""
        super().__init__()
        self.config = config
        self.text = TextEncoder(config)
        self.text_stage2 = TextLayer(config)
        self.rgb = RGBEncoder(config, load_pretrained) if config.uses_rgb else None
        self.boxes = BoxEncoder(config) if config.uses_boxes else None
        self.frame_check = FrameCheck(config) if config.uses_frame_check else None
        self.empty_history = (nn.Parameter(torch.randn(config.num_patches, config.vision_width) * 0.02)
                              if config.uses_visual_history else None)
        if config.uses_vision:
            fused_width = config.vision_width * (2 if config.uses_visual_history else 1)
            fusion = (config.fusion_width, config.fusion_heads, config.attention_dropout_rate,
                      config.fusion_layer_scale)
            self.fusion1 = FusionBlock(fused_width, config.text_width, *fusion)
            self.grid = GridEncoder(config, fused_width)
            self.fusion2 = FusionBlock(config.vision_width, config.text_width, *fusion)
            feature_width = config.vision_width + config.text_width
        else:
            self.fusion1 = self.grid = self.fusion2 = None
            feature_width = config.text_width
        classes = {"action": config.n_actions, "object": config.n_objects, "receptacle": config.n_receptacles}
        self.heads = nn.ModuleDict({name: MLPHead(feature_width, config.head_hidden, classes[name],
                                                  config.dropout) for name in HEADS})
        initialise(self.text_stage2)  # BERT's init; heads keep PyTorch's default
        # built last, so the other parameters start as without them
        self.task_heads = (nn.ModuleDict({name: MLPHead(config.text_width, config.head_hidden, classes,
                                                        config.dropout) for name, classes in TASK_FIELDS.items()})
                           if config.aux_task_weight > 0 else None)

    def encode_frames(self, rgb: Tensor | None, boxes: Tensor | None, rgb_embedding: Tensor | None = None) -> Tensor:
        """Per-frame visual embedding E^O + E^B (only the row's encoders): (N, P, Dv); where the row has a frame
        check, E^O of a frame failing it is the black frame's (``encode_checked_frames``).

        rgb (N, 3, S, S) float in [0, 1], or its E^O already computed by a frozen RGB encoder
        (``rgb_embedding`` (N, P, Dv), any float dtype); boxes (N, S, S) int64 class ids.
        """
        return self.encode_checked_frames(rgb, boxes, rgb_embedding)[0]

    def encode_checked_frames(self, rgb: Tensor | None, boxes: Tensor | None, rgb_embedding: Tensor | None = None,
                              box_embedding: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """``encode_frames``' embedding (N, P, Dv) and, where the row has a frame check, which frames passed it
        ((N,) bool; None without a check). ``box_embedding``: E^B already computed (the export's gather form)."""
        if not self.config.uses_vision:
            raise InvalidInput(f"row {self.config.row!r} uses no camera frames")
        embedding = passed = None
        if self.rgb is not None:
            if rgb_embedding is not None:
                embedding = rgb_embedding.float()
            elif rgb is None:
                raise InvalidInput(f"row {self.config.row!r} needs the RGB image")
            else:
                embedding = self.rgb(rgb)
        if self.boxes is not None:
            if boxes is None:
                raise InvalidInput(f"row {self.config.row!r} needs the box image (detections)")
            if self.frame_check is not None:
                embedding, passed = self.frame_check(embedding, boxes)
            if box_embedding is None:
                box_embedding = self.boxes(boxes)
            embedding = box_embedding if embedding is None else embedding + box_embedding
        return embedding, passed

    def encode_instruction(self, ids: Tensor, mask: Tensor) -> Tensor:
        """E^I: (B, T) ids and bool mask -> (B, T, Dt), zero at padding."""
        return self.text(ids, mask)

    def task_logits(self, instruction: Tensor) -> dict[str, Tensor]:
        """Training only: logits of the ``TASK_FIELDS`` from E^I's [CLS] token, (B, Ti, Dt) -> (B, n_classes)."""
        if self.task_heads is None:
            raise InvalidInput("this model has no task heads (aux_task_weight 0)")
        return {name: head(instruction[:, 0]) for name, head in self.task_heads.items()}

    def forward(self, instruction_ids: Tensor | None, instruction_mask: Tensor,
                subgoal_ids: Tensor | None = None, subgoal_mask: Tensor | None = None,
                current: Tensor | None = None, history: Tensor | None = None,
                history_count: Tensor | None = None,
                instruction_embedding: Tensor | None = None) -> dict[str, Tensor]:
        """Logits of the three heads (``heads.subgoal_loss`` is their loss, ``heads.decode`` their sub-goals).

        instruction (B, Ti) ids/mask, or its cached ``instruction_embedding`` (B, Ti, Dt);
        subgoal (B, Ts) ids/mask; current (B, P, Dv) = encode_frames of the current frame;
        history (B, P, Dv) = mean of the past frames' embeddings, history_count (B,) int64 with
        0 = no past (a learned empty-history embedding stands in). Inputs the row does not use are ignored.
        """
        config = self.config
        if instruction_ids is None and instruction_embedding is None:
            raise InvalidInput("give the instruction as instruction_ids or as its instruction_embedding")
        text = (instruction_embedding if instruction_embedding is not None
                else self.encode_instruction(instruction_ids, instruction_mask))   # (B, Ti, Dt)
        text_mask = instruction_mask
        if config.uses_subgoals:
            if subgoal_ids is None or subgoal_mask is None:
                raise InvalidInput(f"row {config.row!r} needs the sub-goal history (subgoal_ids, subgoal_mask)")
            subgoals = self.text(subgoal_ids, subgoal_mask)                         # (B, Ts, Dt)
            length = max(text.shape[1], subgoals.shape[1])
            text = _pad_tokens(text, length) + _pad_tokens(subgoals, length)      # L (B, T, Dt)
            text_mask = _pad_tokens(text_mask, length) | _pad_tokens(subgoal_mask, length)
        if not config.uses_vision:
            text = self.text_stage2(text, text_mask)
            features = _masked_mean(text, text_mask)                                 # F (B, Dt)
        else:
            if current is None:
                raise InvalidInput(f"row {config.row!r} needs the current frame embedding (current)")
            vision = current                                                         # (B, P, Dv)
            if config.uses_visual_history:
                if history is None or history_count is None:
                    raise InvalidInput(f"row {config.row!r} needs the visual history (history, history_count)")
                has_past = (history_count > 0)[:, None, None]
                past = torch.where(has_past, history, self.empty_history.to(history.dtype))
                vision = torch.cat([past, current], dim=-1)                          # V (B, P, 2Dv)
            vision, text = self.fusion1(vision, text, None, text_mask)               # V_f1, L_f1
            vision, text = self.grid(vision), self.text_stage2(text, text_mask)      # (B, P, Dv), (B, T, Dt)
            vision, text = self.fusion2(vision, text, None, text_mask)               # V_f2, L_f2
            features = torch.cat([vision.mean(1), _masked_mean(text, text_mask)], -1)  # F (B, Dv + Dt)
        return {name: head(features) for name, head in self.heads.items()}

    @staticmethod
    def history_means(frames: Tensor, history_length: int, carried: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """History term of every step of ONE episode from windowed running sums.

        frames (T, P, D) in step order -> means (T, P, D), counts (T,) int64: step t averages frames
        max(0, t - l) .. t - 1; step 0 has count 0 and a zero mean. ``carried`` (T,) bool: False where the
        step's sub-goal was refused, whose frame then leaves the history (as ``StreamingPlanner`` withdraws it):
        step t averages the last l frames of carried-out steps before it.
        """
        if history_length < 1:
            raise InvalidInput(f"history_length must be at least 1, got {history_length}")
        if carried is not None:
            frames = frames[carried]
            steps = torch.cumsum(carried.long(), 0) - carried.long()                # carried-out steps before t
        else:
            steps = torch.arange(frames.shape[0], device=frames.device)
        start = (steps - history_length).clamp(min=0)
        sums = torch.cat([frames.new_zeros((1, *frames.shape[1:]), dtype=torch.float64),
                          frames.to(torch.float64).cumsum(0)])                      # sums[k] = frames[:k] summed
        counts = steps - start
        means = (sums[steps] - sums[start]) / counts.clamp(min=1).to(torch.float64)[:, None, None]
        return means.to(frames.dtype), counts

    def configure_optimizer(self, lr: float, weight_decay: float = 0.01,
                            lr_of: Callable[[str], float] | None = None) -> torch.optim.AdamW:
        """AdamW with weight decay on matrices and embeddings (>= 2-D), none on biases, norms, gammas;
        ``lr_of(parameter name)`` gives a parameter its own learning rate (default ``lr`` for all)."""
        groups: dict[tuple[float, float], list[nn.Parameter]] = {}
        for name, parameter in self.named_parameters():
            if parameter.requires_grad:
                key = (lr_of(name) if lr_of is not None else lr, weight_decay if parameter.dim() >= 2 else 0.0)
                groups.setdefault(key, []).append(parameter)
        return torch.optim.AdamW([{"params": params, "lr": group_lr, "weight_decay": decay}
                                  for (group_lr, decay), params in groups.items()], lr=lr)
