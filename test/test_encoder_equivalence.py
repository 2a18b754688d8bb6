"""The box and grid encoders' fast patch embeddings against the computation they replace: the HF ViTModel
on the class-embedded pixels (box) or on the tokens laid out as a 14x14 grid (stage 2); outputs and gradients."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor, nn

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import preset_config
from hapfi_ros.model.encoders import BoxEncoder, GridEncoder, PatchTableSum, patch_tokens

torch.set_num_threads(1)

CONFIG = preset_config("small", "full", dropout=0.0)   # 112x112 box images, 8x8 patches, 16-channel class embedding


def box_reference(encoder: BoxEncoder, boxes: Tensor) -> Tensor:
    """The box encoder as it was: class embedding per pixel, then ViTModel (its patch conv) on that image."""
    return patch_tokens(encoder.vit, encoder.class_embedding(boxes).permute(0, 3, 1, 2))


def grid_reference(encoder: GridEncoder, tokens: Tensor) -> Tensor:
    """The stage-2 ViT as it was: tokens (B, P, C) as a (B, C, 14, 14) grid through ViTModel (its 1x1 conv)."""
    grid = tokens.transpose(1, 2).reshape(tokens.shape[0], tokens.shape[2], CONFIG.grid_size, CONFIG.grid_size)
    return patch_tokens(encoder.vit, grid)


def output_and_gradients(module: nn.Module, run, seed: int = 3) -> tuple[Tensor, dict[str, Tensor]]:
    """``run()``'s output and the gradients of a fixed random projection of it for every parameter."""
    module.zero_grad(set_to_none=True)
    output = run()
    weights = torch.randn(output.shape, generator=torch.Generator().manual_seed(seed))
    (output * weights).sum().backward()
    return output.detach(), {name: p.grad.clone() for name, p in module.named_parameters()}


def assert_close_gradients(new: dict[str, Tensor], old: dict[str, Tensor], rtol: float, atol: float) -> None:
    assert new.keys() == old.keys()
    for name in old:
        torch.testing.assert_close(new[name], old[name], rtol=rtol, atol=atol, msg=lambda text, n=name: f"{n}: {text}")


def random_boxes(count: int, seed: int = 1) -> Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(0, CONFIG.n_box_classes, (count, CONFIG.image_size, CONFIG.image_size), generator=generator)


def test_patch_table_sum_gradient_is_exact():
    generator = torch.Generator().manual_seed(0)
    table = torch.randn(4, 5, 3, dtype=torch.float64, generator=generator, requires_grad=True)
    classes = torch.randint(0, 5, (7, 4), generator=generator)
    assert torch.autograd.gradcheck(lambda t: PatchTableSum.apply(t, classes), (table,))


def test_box_encoder_equals_class_embedding_then_patch_conv():
    torch.manual_seed(0)
    encoder = BoxEncoder(CONFIG).train()
    boxes = random_boxes(3)
    new, new_grads = output_and_gradients(encoder, lambda: encoder(boxes))
    old, old_grads = output_and_gradients(encoder, lambda: box_reference(encoder, boxes))
    torch.testing.assert_close(new, old, rtol=1e-4, atol=1e-4)
    assert_close_gradients(new_grads, old_grads, rtol=1e-3, atol=1e-4)


def test_box_encoder_in_bfloat16_autocast_stays_close_to_float32():
    """The patch embedding runs in float32 under autocast (oneDNN's bfloat16 conv with a 16-channel input gives
    wrong outputs on some CPUs, torch 2.13); the ViT layers after it round to bfloat16 as before."""
    torch.manual_seed(0)
    encoder = BoxEncoder(CONFIG).eval()
    boxes = random_boxes(2)
    with torch.no_grad():
        reference = box_reference(encoder, boxes)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            patches = encoder.embed_patches(boxes)
            output = encoder(boxes).float()
    assert patches.dtype == torch.float32
    torch.testing.assert_close(output, reference, rtol=0.05, atol=0.05)


def test_grid_encoder_equals_the_1x1_conv_on_the_grid():
    torch.manual_seed(0)
    encoder = GridEncoder(CONFIG, 2 * CONFIG.vision_width).train()
    tokens = torch.randn(3, CONFIG.num_patches, 2 * CONFIG.vision_width)
    new, new_grads = output_and_gradients(encoder, lambda: encoder(tokens))
    old, old_grads = output_and_gradients(encoder, lambda: grid_reference(encoder, tokens))
    torch.testing.assert_close(new, old, rtol=1e-4, atol=1e-4)
    assert_close_gradients(new_grads, old_grads, rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("shape", [(2, 112, 111), (2, 56, 56)])
def test_box_encoder_rejects_other_image_sizes(shape):
    with pytest.raises(InvalidInput, match="112x112"):
        BoxEncoder(CONFIG)(torch.zeros(shape, dtype=torch.int64))
