"""HAPFI: configuration, input tensors, tokenizer, the model and its checkpoint folders."""

from hapfi_ros.model.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from hapfi_ros.model.config import ROWS, HAPFIConfig, preset_config
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.heads import HEADS
from hapfi_ros.model.inputs import box_mask, image_tensor
from hapfi_ros.model.tokenizer import encode_texts, train_tokenizer

__all__ = [
    "HAPFI", "HEADS", "ROWS", "CheckpointError", "HAPFIConfig", "box_mask", "encode_texts", "image_tensor",
    "load_checkpoint", "preset_config", "save_checkpoint", "train_tokenizer",
]
