"""The encoders' faster computations against the ones they replace, outputs and gradients: the box and grid
patch embeddings against the ViT's own patch convolution on the class-embedded pixels (box) or on the tokens
laid out as a 14x14 grid (stage 2), the float32 attention under bfloat16 autocast against SDPA in float32,
BERT's padding mask against the unpadded text, the transformers folder of ``models/vit-synth``, and the
fusion's softmax without its explicit row-maximum shift against the one with it."""

from __future__ import annotations

import json

import pytest
import torch
from torch import Tensor, nn

from hapfi_ros.errors import InvalidInput
from hapfi_ros.model import fusion
from hapfi_ros.model.checkpoint import load_checkpoint
from hapfi_ros.model.config import preset_config
from hapfi_ros.model.encoders import BoxEncoder, GridEncoder, PatchTableSum, TextEncoder, patch_tokens
from hapfi_ros.model.transformer import ViT, attention, load_vit_folder, save_vit_folder
from hapfi_ros.paths import find_shipped_model

torch.set_num_threads(1)

CONFIG = preset_config("small", "full", dropout=0.0)   # 112x112 box images, 8x8 patches, 16-channel class embedding


def box_reference(encoder: BoxEncoder, boxes: Tensor) -> Tensor:
    """The box encoder as it was: class embedding per pixel, then the ViT (its patch conv) on that image."""
    return patch_tokens(encoder.vit, encoder.class_embedding(boxes).permute(0, 3, 1, 2))


def grid_reference(encoder: GridEncoder, tokens: Tensor) -> Tensor:
    """The stage-2 ViT as it was: tokens (B, P, C) as a (B, C, 14, 14) grid through the ViT (its 1x1 conv)."""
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
    """Patches of mixed classes and patches of one class throughout (summed per class in the backward)."""
    generator = torch.Generator().manual_seed(0)
    table = torch.randn(4, 5, 3, dtype=torch.float64, generator=generator, requires_grad=True)
    classes = torch.randint(0, 5, (9, 4), generator=generator)
    classes[[1, 4, 5]] = torch.tensor([[2], [0], [2]])
    assert torch.autograd.gradcheck(lambda t: PatchTableSum.apply(t, classes), (table,))


def test_box_table_is_kept_without_autograd_and_follows_the_weights():
    """Without autograd the weights-only table is computed once (the same tensor next time, the same output as
    computed afresh); a weight changed in place (an optimizer step, load_state_dict) computes it again."""
    torch.manual_seed(0)
    encoder = BoxEncoder(CONFIG).eval()
    boxes = random_boxes(2)
    with torch.inference_mode():
        first, table = encoder(boxes), encoder.patch_table()
        assert encoder.patch_table() is table
        assert torch.equal(encoder(boxes), first)
    with torch.no_grad():
        fresh = torch.einsum("dkq,ck->qcd", encoder.vit.embeddings.patch_embeddings.projection.weight.flatten(2),
                             encoder.class_embedding.weight)
        assert torch.equal(encoder.patch_table(), fresh)
        encoder.class_embedding.weight.mul_(2.0)
        changed = encoder.patch_table()
    assert changed is not table
    torch.testing.assert_close(changed, 2.0 * fresh)
    encoder.train()
    assert encoder.patch_table().requires_grad                 # with autograd: computed in the graph each time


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


def test_attention_in_bfloat16_autocast_runs_in_float32_and_matches_sdpa():
    """Under CPU autocast the attention gets bfloat16 query/key/value and returns bfloat16, computed in float32."""
    query, key, value = (torch.randn(2, 4, 9, 32, generator=torch.Generator().manual_seed(seed)).bfloat16()
                         for seed in range(3))
    mask = torch.ones(2, 1, 9, 9, dtype=torch.bool)
    mask[1, ..., 6:] = False
    with torch.autocast("cpu", dtype=torch.bfloat16):
        output = attention(query, key, value, mask, dropout=0.0)
    reference = torch.nn.functional.scaled_dot_product_attention(query.float(), key.float(), value.float(), mask)
    assert output.dtype == torch.bfloat16 and output.shape == (2, 9, 4 * 32)
    torch.testing.assert_close(output.float(), reference.transpose(1, 2).reshape(2, 9, -1), rtol=1e-2, atol=1e-2)


def test_text_encoder_padding_changes_nothing_of_the_real_tokens():
    """BERT's padding mask: a padded text's real tokens get what the text alone gets, in float32 and bfloat16."""
    torch.manual_seed(0)
    encoder = TextEncoder(preset_config("small", "lang", dropout=0.0, text_vocab_size=50)).eval()
    ids = torch.randint(1, 50, (2, 11), generator=torch.Generator().manual_seed(2))
    mask = torch.ones(2, 11, dtype=torch.bool)
    mask[0, 7:] = False
    for bf16 in (False, True):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16), torch.no_grad():
            padded = encoder(ids, mask).float()
            alone = encoder(ids[:1, :7], mask[:1, :7]).float()
        tolerance = {"rtol": 0.05, "atol": 0.05} if bf16 else {"rtol": 1e-5, "atol": 1e-5}
        torch.testing.assert_close(padded[0, :7], alone[0], **tolerance)
        assert torch.equal(padded[0, 7:], torch.zeros_like(padded[0, 7:]))


def test_the_shipped_vit_folder_in_transformers_names_loads_as_the_full_row_holds_it(tmp_path):
    """``models/vit-synth`` (written by transformers' ViTModel.save_pretrained, its older parameter names) loads
    into the project's ViT with the weights the full row copied, and a folder written back loads the same."""
    vit = load_vit_folder(find_shipped_model("vit-synth"))
    shipped = load_checkpoint(find_shipped_model("hapfi-full"))[0].rgb.vit
    assert vit.state_dict().keys() == shipped.state_dict().keys()
    assert all(torch.equal(vit.state_dict()[name], tensor) for name, tensor in shipped.state_dict().items())
    save_vit_folder(vit, tmp_path / "vit")
    again = load_vit_folder(tmp_path / "vit")
    pixels = torch.rand(2, 3, 112, 112, generator=torch.Generator().manual_seed(0))
    assert isinstance(again, ViT) and torch.equal(again.eval()(pixels), vit.eval()(pixels))


def shifted_bi_attention(attention: fusion.BiAttention, vision: Tensor, text: Tensor, vision_mask: Tensor,
                         text_mask: Tensor) -> tuple[Tensor, Tensor]:
    """BiAttention.forward as it was, each softmax's input shifted by its row maximum first."""
    query = attention._split(attention.vision_query(vision)) * attention.scale
    key = attention._split(attention.text_key(text))
    logits = (query @ key.transpose(-1, -2)).clamp(-fusion.LOGIT_CLAMP, fusion.LOGIT_CLAMP)
    logits_t = logits.transpose(-1, -2).masked_fill(~vision_mask[:, None, None, :], float("-inf"))
    logits = logits.masked_fill(~text_mask[:, None, None, :], float("-inf"))
    vision_probs = torch.softmax(logits - logits.amax(-1, keepdim=True), dim=-1)
    text_probs = torch.softmax(logits_t - logits_t.amax(-1, keepdim=True), dim=-1)
    to_vision = attention._merge(vision_probs @ attention._split(attention.text_value(text)))
    to_text = attention._merge(text_probs @ attention._split(attention.vision_value(vision)))
    return attention.vision_out(to_vision), attention.text_out(to_text)


def test_fusion_softmax_without_the_explicit_shift_is_the_same():
    torch.manual_seed(0)
    attention = fusion.BiAttention(32, 24, 16, 2, dropout=0.0)
    vision, text = torch.randn(2, 10, 32) * 10, torch.randn(2, 6, 24) * 10
    vision_mask, text_mask = torch.ones(2, 10, dtype=torch.bool), torch.ones(2, 6, dtype=torch.bool)
    vision_mask[0, 7:], text_mask[1, 4:] = False, False
    def both(outputs: tuple[Tensor, Tensor]) -> Tensor:
        return torch.cat([output.flatten() for output in outputs])

    new, new_grads = output_and_gradients(attention, lambda: both(attention(vision, text, vision_mask, text_mask)))
    old, old_grads = output_and_gradients(attention, lambda: both(shifted_bi_attention(attention, vision, text,
                                                                                       vision_mask, text_mask)))
    torch.testing.assert_close(new, old, rtol=1e-5, atol=1e-5)
    assert_close_gradients(new_grads, old_grads, rtol=1e-3, atol=1e-3)


def test_a_vit_folder_of_another_kind_or_frames_of_another_size_are_refused(tmp_path):
    vit = load_vit_folder(find_shipped_model("vit-synth"))
    save_vit_folder(vit, tmp_path / "vit")
    config = json.loads((tmp_path / "vit" / "config.json").read_text())
    (tmp_path / "vit" / "config.json").write_text(json.dumps({**config, "layer_norm_eps": 1e-6}))
    with pytest.raises(InvalidInput, match="another kind of ViT: layer_norm_eps"):
        load_vit_folder(tmp_path / "vit")
    with pytest.raises(InvalidInput, match="takes 3x112x112 images, got 3x96x96"):
        vit(torch.zeros(1, 3, 96, 96))
