"""HAPFI's configuration: which inputs a model uses (the rows of the paper's Table 1) and its sizes."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from hapfi_ros.errors import InvalidInput
from hapfi_ros.vocab import ACTIONS, NAVIGATE_TARGETS, OBJECTS, RECEPTACLES

#: Table 1 rows: lang = (S_<n, I); current = (O_n, B_n, I); rgb-history = (O_n, O_<n, S_<n, I);
#: full = (O_n, B_n, O_<n, B_<n, S_<n, I). A switched-off input is absent: no module is built for it.
#: boxes = (B_n, B_<n, S_<n, I), no RGB: the detector-only row for a robot with any detector of ALFRED's classes
#: (it reads no pixel of a frame, so no camera changes what it predicts).
ROWS: tuple[str, ...] = ("lang", "current", "rgb-history", "full", "boxes")
PRESETS: tuple[str, ...] = ("small", "paper")
#: What the instruction I is: the goal alone (the paper's setting), or the goal and ALFRED's step-by-step
#: instructions (FILM's other setting; ``tokenizer.instruction_text``).
INSTRUCTIONS: tuple[str, ...] = ("goal", "goal+steps")
#: ``max_instruction_tokens`` of a goal+steps row: 99.7 % of ALFRED train annotations fit (median 87 tokens).
STEPS_INSTRUCTION_TOKENS = 256
#: Attention heads of the frame check's ViT layer (``frame_check_width`` must be a multiple).
FRAME_CHECK_HEADS = 4

_ROW_INPUTS: dict[str, dict[str, bool]] = {
    "lang": {"rgb": False, "boxes": False, "visual_history": False, "subgoals": True},
    "current": {"rgb": True, "boxes": True, "visual_history": False, "subgoals": False},
    "rgb-history": {"rgb": True, "boxes": False, "visual_history": True, "subgoals": True},
    "full": {"rgb": True, "boxes": True, "visual_history": True, "subgoals": True},
    "boxes": {"rgb": False, "boxes": True, "visual_history": True, "subgoals": True},
}


@dataclass
class HAPFIConfig:
    """Sizes and switches of one HAPFI model; the defaults are the ``small`` preset, ``full`` row."""

    row: str = "full"
    preset: str = "small"
    # vision: RGB ViT (O_k -> E^O), box ViT (B_k -> E^B), stage-2 ViT on the fused 14x14 grid
    image_size: int = 112            # small: 112 with patch 8 -> 14x14 grid; paper: 224 with patch 16
    patch_size: int = 8
    # The small sizes fit the budget of this project's shipped models on 2 CPU cores (training rates in
    # benchmarks/README.md). The paper preset below is ViT-B/16 and BERT-base.
    vision_width: int = 128          # E^O and E^B width (they are summed, so one width)
    rgb_layers: int = 2
    rgb_heads: int = 4
    rgb_mlp: int = 256
    box_layers: int = 1
    box_heads: int = 4
    box_mlp: int = 256
    box_class_dim: int = 16          # class ids are embedded into this many channels before the box ViT
    stage2_layers: int = 1
    stage2_heads: int = 4
    stage2_mlp: int = 256
    # language: BERT for E^I and E^S, one BERT layer in stage 2
    text_width: int = 128
    text_layers: int = 2
    text_heads: int = 4
    text_mlp: int = 512
    # mutually attentive fusion (GLIP bidirectional attention)
    fusion_width: int = 128
    fusion_heads: int = 4
    fusion_layer_scale: float = 1e-4  # initial residual gamma, as GLIP
    head_hidden: int = 256           # hidden width of the three 3-layer MLP heads
    max_instruction_tokens: int = 48
    max_subgoal_tokens: int = 96     # the sub-goal history keeps its most recent tokens when longer
    history_length: int = 4          # l, default for inference; any l >= 1 works (parameter-free mean)
    navigate_target: str = "location"
    instructions: str = "goal"       # INSTRUCTIONS; a checkpoint written before it reads as "goal"
    text_vocab_size: int = 0         # set from the tokenizer: tokenizer.get_vocab_size()
    n_actions: int = len(ACTIONS)
    n_objects: int = len(OBJECTS)
    n_receptacles: int = len(RECEPTACLES)
    n_box_classes: int = len(OBJECTS)  # 0 = nothing, OBJECT_INDEX[label] for a detected label
    pretrained_vit: str | None = None  # local ViT folder (transformer.load_vit_folder), RGB encoder; no download
    freeze_rgb: bool = False         # the RGB ViT is not trained (no dropout, no gradient; its output can be cached)
    subgoal_words: bool = False      # the sub-goal history's class names as words ("salt shaker", not "SaltShaker")
    refusal_input: bool = False      # the sub-goals refused since the last success, and why, read after S_<n
    #: Rows reading RGB and boxes: a frame whose ``FrameCheck`` logit is below this is read as a black frame
    #: (``hapfi frame-check`` fits the check and sets it); None = no check.
    frame_check_threshold: float | None = None
    frame_check_width: int = 64
    # training only: loss weight of task heads that predict ALFRED's task_type and pddl_params from the
    # instruction's [CLS] (0 = no task heads); never used at inference, never saved in a checkpoint
    aux_task_weight: float = 0.0
    dropout: float = 0.1
    #: Dropout on attention probabilities (ViTs, BERT, fusion); None = ``dropout`` (``attention_dropout_rate``).
    #: 0 keeps SDPA's fused CPU kernel in training; any other value takes its math path (docs/performance.md).
    attention_dropout: float | None = None

    def __post_init__(self) -> None:
        if self.row not in ROWS:
            raise InvalidInput(f"unknown row {self.row!r}; choose one of {', '.join(ROWS)}")
        if self.preset not in PRESETS:
            raise InvalidInput(f"unknown preset {self.preset!r}; choose one of {', '.join(PRESETS)}")
        if self.navigate_target not in NAVIGATE_TARGETS:
            raise InvalidInput(f"unknown navigate_target {self.navigate_target!r}; "
                               f"choose one of {', '.join(NAVIGATE_TARGETS)}")
        if self.instructions not in INSTRUCTIONS:
            raise InvalidInput(f"unknown instructions {self.instructions!r}; choose one of {', '.join(INSTRUCTIONS)}")
        if self.image_size % self.patch_size:
            raise InvalidInput(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        for width, heads in (("vision_width", "rgb_heads"), ("vision_width", "box_heads"),
                             ("vision_width", "stage2_heads"), ("text_width", "text_heads"),
                             ("fusion_width", "fusion_heads")):
            if getattr(self, width) % getattr(self, heads):
                raise InvalidInput(f"{width} {getattr(self, width)} is not divisible by "
                                   f"{heads} {getattr(self, heads)}")
        if self.aux_task_weight < 0:
            raise InvalidInput(f"aux_task_weight must not be negative, got {self.aux_task_weight}")
        if self.history_length < 1:
            raise InvalidInput(f"history_length must be at least 1, got {self.history_length}")
        if self.frame_check_width < FRAME_CHECK_HEADS or self.frame_check_width % FRAME_CHECK_HEADS:
            raise InvalidInput(f"frame_check_width must be a positive multiple of {FRAME_CHECK_HEADS} (its ViT's "
                               f"heads), got {self.frame_check_width}")
        if self.frame_check_threshold is not None and not (self.uses_rgb and self.uses_boxes and self.freeze_rgb):
            raise InvalidInput(f"a frame check needs a row reading RGB and boxes with a frozen RGB encoder; "
                               f"row {self.row!r} (freeze_rgb {self.freeze_rgb}) has none")
        if self.max_instruction_tokens < 2 or self.max_subgoal_tokens < 2:
            raise InvalidInput("max_instruction_tokens and max_subgoal_tokens must be at least 2 ([CLS], [SEP])")

    @property
    def attention_dropout_rate(self) -> float:
        """The attention probabilities' dropout: ``attention_dropout``, or ``dropout`` where that is None."""
        return self.dropout if self.attention_dropout is None else self.attention_dropout

    @property
    def uses_rgb(self) -> bool:
        return _ROW_INPUTS[self.row]["rgb"]

    @property
    def uses_boxes(self) -> bool:
        return _ROW_INPUTS[self.row]["boxes"]

    @property
    def uses_visual_history(self) -> bool:
        return _ROW_INPUTS[self.row]["visual_history"]

    @property
    def uses_subgoals(self) -> bool:
        return _ROW_INPUTS[self.row]["subgoals"]

    @property
    def uses_frame_check(self) -> bool:
        return self.frame_check_threshold is not None

    @property
    def uses_vision(self) -> bool:
        return self.uses_rgb or self.uses_boxes

    @property
    def grid_size(self) -> int:
        """Side of the patch grid (14 in both presets)."""
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        """P, the number of visual tokens per frame."""
        return self.grid_size ** 2

    @property
    def max_text_tokens(self) -> int:
        """Length of L, the instruction and sub-goal embeddings padded to one length."""
        return max(self.max_instruction_tokens, self.max_subgoal_tokens)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Any) -> HAPFIConfig:
        """Read a config written by ``to_dict``; unknown keys are an error."""
        if not isinstance(data, dict):
            raise InvalidInput(f"a model config must be a JSON object, got {type(data).__name__}")
        known = {field.name for field in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InvalidInput(f"unknown model config key(s): {', '.join(unknown)}")
        try:
            return cls(**data)
        except TypeError as error:
            raise InvalidInput(f"bad model config: {error}") from None


_PRESET_SIZES: dict[str, dict[str, Any]] = {
    "small": {},
    # ViT-B/16 at 224 for both image encoders, BERT-base width and depth for language.
    "paper": {
        "image_size": 224, "patch_size": 16, "vision_width": 768,
        "rgb_layers": 12, "rgb_heads": 12, "rgb_mlp": 3072,
        "box_layers": 12, "box_heads": 12, "box_mlp": 3072,
        "stage2_layers": 4, "stage2_heads": 12, "stage2_mlp": 3072,
        "text_width": 768, "text_layers": 12, "text_heads": 12, "text_mlp": 3072,
        "fusion_width": 768, "fusion_heads": 8, "head_hidden": 768,
    },
}


def preset_config(preset: str, row: str, **overrides: Any) -> HAPFIConfig:
    """The ``small`` or ``paper`` sizes for one Table 1 row, with field overrides."""
    if preset not in _PRESET_SIZES:
        raise InvalidInput(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    return HAPFIConfig.from_dict({**_PRESET_SIZES[preset], "preset": preset, "row": row, **overrides})
