"""HAPFI: config, input tensors, tokenizer, shapes, masking, history means, gradients, row switches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hapfi_ros.alfred.trajectories import load_episodes
from hapfi_ros.errors import InvalidInput
from hapfi_ros.model.config import ROWS, HAPFIConfig, preset_config
from hapfi_ros.model.fusion import FusionBlock
from hapfi_ros.model.hapfi import HAPFI
from hapfi_ros.model.heads import HEADS, decode, subgoal_loss
from hapfi_ros.model.inputs import box_mask, image_input
from hapfi_ros.model.tokenizer import encode_texts, train_tokenizer
from hapfi_ros.model.transformer import ViT, ViTSettings, save_vit_folder
from hapfi_ros.subgoal import SubGoal, history_string
from hapfi_ros.vocab import ACTIONS, OBJECT_INDEX, OBJECTS, RECEPTACLES

from .conftest import FIXTURE_ALFRED

torch.set_num_threads(1)

TEXTS = [
    "Put a chilled plate on the counter left of the sink.",
    "Grab the plate from the corner, cool the plate in the refrigerator, put the plate by the sink.",
    "Pick up the apple and put it in the fridge.",
    "Slice the tomato with the knife and place a slice in the microwave.",
    "Turn on the lamp while holding the pencil.",
]
TINY = {"image_size": 28, "patch_size": 2, "vision_width": 32, "rgb_layers": 1, "rgb_heads": 2, "rgb_mlp": 64,
        "box_layers": 1, "box_heads": 2, "box_mlp": 64, "box_class_dim": 4, "stage2_layers": 1,
        "stage2_heads": 2, "stage2_mlp": 64, "text_width": 24, "text_layers": 1, "text_heads": 2,
        "text_mlp": 48, "fusion_width": 16, "fusion_heads": 2, "head_hidden": 32,
        "max_instruction_tokens": 24, "max_subgoal_tokens": 32}


def tiny_tokenizer():
    return train_tokenizer(TEXTS * 3, vocab_size=300)


def tiny_model(row: str, tokenizer=None, seed: int = 0, **overrides) -> HAPFI:
    """A small-preset HAPFI shrunk to test size (still a 14x14 grid), in eval mode."""
    tokenizer = tokenizer or tiny_tokenizer()
    torch.manual_seed(seed)
    config = preset_config("small", row, text_vocab_size=tokenizer.get_vocab_size(), **{**TINY, **overrides})
    return HAPFI(config).eval()


def random_frames(config: HAPFIConfig, count: int, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    rgb = torch.rand((count, 3, config.image_size, config.image_size), generator=generator)
    boxes = torch.randint(0, config.n_box_classes, (count, config.image_size, config.image_size),
                          generator=generator)
    return rgb, boxes


def text_inputs(tokenizer, config: HAPFIConfig, instructions, histories, instruction_tokens=None,
                subgoal_tokens=None):
    ids, mask = map(torch.from_numpy, encode_texts(tokenizer, instructions,
                                                   instruction_tokens or config.max_instruction_tokens))
    subgoal_ids, subgoal_mask = map(torch.from_numpy, encode_texts(
        tokenizer, histories, subgoal_tokens or config.max_subgoal_tokens, keep="end"))
    return {"instruction_ids": ids, "instruction_mask": mask, "subgoal_ids": subgoal_ids,
            "subgoal_mask": subgoal_mask}


def run(model: HAPFI, tokenizer, instructions, histories, frames=None, history=None, counts=None, **tokens):
    """Logits for a batch; frames (rgb, boxes) for the current frame, history (B, P, D) means."""
    inputs = text_inputs(tokenizer, model.config, instructions, histories, **tokens)
    with torch.no_grad():
        current = model.encode_frames(*frames) if frames is not None else None
        logits = model(**inputs, current=current, history=history, history_count=counts)
    return logits


HISTORIES = ["", "Navigate Fridge OpenObject Fridge PickupObject Apple"]


# --- config -------------------------------------------------------------------------------------------

def test_config_round_trip_and_rows():
    config = preset_config("small", "rgb-history", text_vocab_size=123, dropout=0.0)
    assert HAPFIConfig.from_dict(config.to_dict()) == config
    assert (config.uses_rgb, config.uses_boxes, config.uses_visual_history, config.uses_subgoals) == \
        (True, False, True, True)
    assert config.num_patches == 196
    lang = preset_config("small", "lang")
    assert not lang.uses_vision and lang.uses_subgoals
    current = preset_config("small", "current")
    assert current.uses_boxes and not current.uses_subgoals and not current.uses_visual_history
    paper = preset_config("paper", "full")
    assert (paper.image_size, paper.patch_size, paper.vision_width, paper.text_width, paper.text_layers) == \
        (224, 16, 768, 768, 12)
    assert paper.grid_size == 14


def test_attention_dropout_follows_dropout_unless_set():
    """A config without the field (every checkpoint before it) keeps dropout on the attention probabilities as well;
    set, it reaches every attention (ViTs, BERT, fusion) and the hidden dropout stays."""
    model = HAPFI(preset_config("small", "full", text_vocab_size=50, dropout=0.1))
    assert model.config.attention_dropout_rate == 0.1
    assert model.fusion1.attention.dropout.p == 0.1 and model.boxes.vit.config.attention_probs_dropout_prob == 0.1
    model = HAPFI(preset_config("small", "full", text_vocab_size=50, dropout=0.1, attention_dropout=0.0))
    vits = (model.boxes.vit, model.grid.vit, model.text.bert)
    assert all(vit.config.attention_probs_dropout_prob == 0.0 and vit.config.hidden_dropout_prob == 0.1
               for vit in vits)
    assert model.text_stage2.layer.attention.self.attention_dropout == 0.0
    assert model.fusion1.attention.dropout.p == model.fusion2.attention.dropout.p == 0.0
    assert model.heads["action"].net[2].p == 0.1


@pytest.mark.parametrize("bad, message", [
    ({"row": "everything"}, "unknown row"),
    ({"preset": "huge"}, "unknown preset"),
    ({"colour": 1}, "unknown model config key"),
    ({"image_size": 30, "patch_size": 8}, "not a multiple"),
    ({"text_width": 30, "text_heads": 4}, "not divisible"),
    ({"navigate_target": "somewhere"}, "navigate_target"),
])
def test_config_rejects_bad_values(bad, message):
    with pytest.raises(InvalidInput, match=message):
        HAPFIConfig.from_dict({**HAPFIConfig().to_dict(), **bad})


def test_model_needs_text_vocab_size():
    with pytest.raises(InvalidInput, match="text_vocab_size"):
        HAPFI(preset_config("small", "lang", **TINY))


# --- inputs -------------------------------------------------------------------------------------------

def test_image_input_resizes_to_unit_range():
    rgb = np.zeros((300, 200, 3), dtype=np.uint8)
    rgb[:, :, 0] = 255
    rgb[:150, :, 2] = 51
    array = image_input(rgb, 28)
    assert array.shape == (3, 28, 28) and array.dtype == np.float32
    assert np.allclose(array[0], np.ones((28, 28)))
    assert np.allclose(array[2, :14], np.full((14, 28), 0.2)) and float(array[2, 14:].max()) == 0.0
    with pytest.raises(InvalidInput, match="uint8"):
        image_input(rgb.astype(np.float32), 28)
    with pytest.raises(InvalidInput, match="height, width, 3"):
        image_input(rgb[:, :, 0], 28)


def test_image_input_is_torch_s_division_bit_for_bit():
    rgb = np.random.default_rng(0).integers(0, 256, (28, 28, 3), dtype=np.uint8)  # every uint8 value likely
    divided = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)
    assert np.array_equal(image_input(rgb, 28), divided.numpy())
    every = np.arange(256, dtype=np.uint8).repeat(3).reshape(16, 16, 3)
    assert np.array_equal(image_input(every, 16), torch.from_numpy(every).permute(2, 0, 1).float().div_(255.0))


def test_box_mask_draws_smaller_box_on_top_and_clips():
    detections = [
        {"label": "Apple", "score": 0.9, "bbox": [10, 10, 20, 20]},           # small, on top of the table
        {"label": "DiningTable", "score": 0.8, "bbox": [0, 0, 50, 50]},
        {"label": "Unicorn", "score": 0.99, "bbox": [80, 80, 90, 90]},        # unknown label: skipped
        {"label": "Mug", "score": 0.1, "bbox": [60, 60, 70, 70]},             # below threshold
        {"label": "knife", "score": 0.7, "bbox": [90, -20, 140, 10]},         # clipped; lower-case label
    ]
    mask = box_mask(detections, width=100, height=100, size=10, score_threshold=0.5)
    assert mask.shape == (10, 10) and mask.dtype == np.int64
    assert int(mask[1, 1]) == OBJECT_INDEX["Apple"]
    assert int(mask[0, 0]) == int(mask[4, 4]) == OBJECT_INDEX["DiningTable"]
    assert int(mask[8, 8]) == 0 and int(mask[6, 6]) == 0
    assert int(mask[0, 9]) == OBJECT_INDEX["Knife"] and int(mask[1, 9]) == 0
    # the same boxes in the other order give the same mask: order never decides what is on top
    assert np.array_equal(box_mask(detections[::-1], 100, 100, 10, 0.5), mask)
    # scaling of a non-square image: x by 10/200, y by 10/100
    wide = box_mask([{"label": "Apple", "score": 1.0, "bbox": [100, 0, 200, 50]}], 200, 100, 10)
    assert (wide[:5, 5:] == OBJECT_INDEX["Apple"]).all() and int(wide.sum()) == 25 * OBJECT_INDEX["Apple"]


def test_box_mask_rejects_malformed_detections():
    with pytest.raises(InvalidInput, match="bbox"):
        box_mask([{"label": "Apple", "score": 1.0, "bbox": [1, 2, 3]}], 10, 10, 10)
    with pytest.raises(InvalidInput, match="positive"):
        box_mask([], 0, 10, 10)


# --- tokenizer ----------------------------------------------------------------------------------------

def test_tokenizer_keeps_vocabulary_names_whole():
    tokenizer = tiny_tokenizer()
    assert tokenizer.token_to_id("[PAD]") == 0
    for name in ACTIONS + OBJECTS[1:] + RECEPTACLES[1:]:
        assert tokenizer.encode(name, add_special_tokens=False).tokens == [name.lower()], name
    history = history_string([SubGoal("Navigate", "CounterTop"), SubGoal("PickupObject", "Pencil")])
    assert tokenizer.encode(history, add_special_tokens=False).tokens == [
        "navigate", "countertop", "pickupobject", "pencil"]
    # a name inside a longer word is not split out of it
    assert "pen" not in tokenizer.encode("pencil", add_special_tokens=False).tokens


def test_encode_texts_truncation_and_mask():
    tokenizer = tiny_tokenizer()
    text = "Navigate Fridge OpenObject Fridge PickupObject Apple"
    ids, mask = encode_texts(tokenizer, [text, ""], max_tokens=5, keep="end")
    cls, sep = tokenizer.token_to_id("[CLS]"), tokenizer.token_to_id("[SEP]")
    recent = [tokenizer.token_to_id(t) for t in ("fridge", "pickupobject", "apple")]
    assert ids.tolist() == [[cls, *recent, sep], [cls, sep, 0, 0, 0]]
    assert mask.tolist() == [[True] * 5, [True, True, False, False, False]]
    first, _ = encode_texts(tokenizer, [text], max_tokens=5)
    assert first[0, 1:4].tolist() == [tokenizer.token_to_id(t) for t in ("navigate", "fridge", "openobject")]
    with pytest.raises(InvalidInput, match="keep"):
        encode_texts(tokenizer, [text], 5, keep="middle")


def test_tokenizer_on_real_alfred_fixture_instructions():
    episodes = load_episodes(FIXTURE_ALFRED, "train", "location")
    assert episodes, f"no fixture episodes under {FIXTURE_ALFRED}"
    tokenizer = train_tokenizer([episode.instruction for episode in episodes], vocab_size=500)
    ids, mask = encode_texts(tokenizer, [episodes[0].instruction], 48)
    assert int(mask.sum()) > 3 and (ids[mask] != tokenizer.token_to_id("[UNK]")).all()


# --- shapes -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("row", ROWS)
def test_output_shapes_of_the_small_preset(row):
    tokenizer = tiny_tokenizer()
    torch.manual_seed(0)
    model = HAPFI(preset_config("small", row, text_vocab_size=tokenizer.get_vocab_size())).eval()
    config = model.config
    frames = random_frames(config, 2) if config.uses_vision else None
    history = counts = None
    if config.uses_visual_history:
        history, counts = torch.zeros(2, 196, config.vision_width), torch.tensor([0, 1])
    if frames is not None:
        with torch.no_grad():
            assert model.encode_frames(*frames).shape == (2, 196, model.config.vision_width)
    logits = run(model, tokenizer, TEXTS[:2], HISTORIES, frames, history, counts)
    assert {name: tuple(value.shape) for name, value in logits.items()} == {
        "action": (2, 9), "object": (2, len(OBJECTS)), "receptacle": (2, 38)}
    assert all(torch.isfinite(value).all() for value in logits.values())


def test_loss_is_the_mean_of_the_three_cross_entropies():
    tokenizer = tiny_tokenizer()
    model = tiny_model("lang", tokenizer)
    inputs = text_inputs(tokenizer, model.config, TEXTS[:2], HISTORIES)
    targets = torch.tensor([[0, 5, 0], [2, 7, 3]])
    logits = model(**inputs)
    expected = sum(torch.nn.functional.cross_entropy(logits[name], targets[:, column])
                   for column, name in enumerate(HEADS)) / 3
    assert torch.allclose(subgoal_loss(logits, targets), expected)


def test_decode_is_the_argmax_of_each_head():
    logits = {name: torch.randn(3, classes) for name, classes in
              (("action", len(ACTIONS)), ("object", len(OBJECTS)), ("receptacle", len(RECEPTACLES)))}
    subgoals = decode(logits)
    assert [subgoal.indices for subgoal in subgoals] == [
        tuple(int(logits[name][row].argmax()) for name in HEADS) for row in range(3)]


# --- masking --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("row", ["lang", "full"])
def test_padding_tokens_do_not_change_the_output(row):
    tokenizer = tiny_tokenizer()
    model = tiny_model(row, tokenizer)
    config = model.config
    frames = random_frames(config, 2) if config.uses_vision else None
    history = counts = None
    if config.uses_visual_history:
        history, counts = model.encode_frames(*random_frames(config, 2, seed=5)).detach(), torch.tensor([1, 3])
    long = run(model, tokenizer, TEXTS[2:4], HISTORIES, frames, history, counts)
    short = run(model, tokenizer, TEXTS[2:4], HISTORIES, frames, history, counts, instruction_tokens=20,
                subgoal_tokens=12)
    for name in HEADS:
        assert torch.allclose(long[name], short[name], atol=1e-5), name
    # and each sample of the padded batch equals that sample alone
    alone = run(model, tokenizer, TEXTS[3:4], HISTORIES[1:], None if frames is None else (frames[0][1:],
                frames[1][1:]), None if history is None else history[1:], None if counts is None else counts[1:])
    for name in HEADS:
        assert torch.allclose(long[name][1:], alone[name], atol=1e-5), name


def test_fusion_masks_padded_tokens_on_both_sides():
    torch.manual_seed(0)
    block = FusionBlock(vision_width=8, text_width=6, width=8, heads=2, dropout=0.0, layer_scale=1.0).eval()
    vision, text = torch.randn(1, 5, 8), torch.randn(1, 4, 6)
    vision_mask = torch.tensor([[True, True, True, False, False]])
    text_mask = torch.tensor([[True, True, False, False]])
    out_vision, out_text = block(vision, text, vision_mask, text_mask)
    noisy_vision, noisy_text = vision.clone(), text.clone()
    noisy_vision[:, 3:] += 100.0
    noisy_text[:, 2:] -= 100.0
    again_vision, again_text = block(noisy_vision, noisy_text, vision_mask, text_mask)
    assert torch.allclose(out_vision[:, :3], again_vision[:, :3], atol=1e-5)
    assert torch.allclose(out_text[:, :2], again_text[:, :2], atol=1e-5)
    # without the masks the padding would change the real tokens: the test above can fail
    unmasked_vision, unmasked_text = block(noisy_vision, noisy_text, None, None)
    assert not torch.allclose(out_text[:, :2], unmasked_text[:, :2], atol=1e-3)


def test_no_past_uses_the_empty_history_embedding_whatever_the_history_slot_holds():
    tokenizer = tiny_tokenizer()
    model = tiny_model("full", tokenizer)
    frames = random_frames(model.config, 2)
    zeros = torch.zeros(2, 196, model.config.vision_width)
    noise = torch.randn(2, 196, model.config.vision_width) * 10
    empty = run(model, tokenizer, TEXTS[:2], HISTORIES, frames, zeros, torch.tensor([0, 0]))
    filled = run(model, tokenizer, TEXTS[:2], HISTORIES, frames, noise, torch.tensor([0, 0]))
    with_past = run(model, tokenizer, TEXTS[:2], HISTORIES, frames, noise, torch.tensor([0, 2]))
    for name in HEADS:
        assert torch.allclose(empty[name], filled[name], atol=1e-6)
        assert torch.allclose(empty[name][0], with_past[name][0], atol=1e-6)
    assert not torch.allclose(empty["object"][1], with_past["object"][1], atol=1e-6)


# --- history means --------------------------------------------------------------------------------------

def test_history_means_average_the_last_l_frames():
    frames = torch.randn(7, 3, 4)
    means, counts = HAPFI.history_means(frames, history_length=3)
    assert counts.tolist() == [0, 1, 2, 3, 3, 3, 3]
    assert torch.equal(means[0], torch.zeros(3, 4))
    for step in range(1, 7):
        expected = frames[max(0, step - 3):step].mean(0)
        assert torch.allclose(means[step], expected, atol=1e-6), step
    # frames older than l do not count
    changed = frames.clone()
    changed[0] += 50.0
    changed_means, _ = HAPFI.history_means(changed, history_length=3)
    assert torch.allclose(changed_means[4:], means[4:], atol=1e-6)
    assert not torch.allclose(changed_means[1:4], means[1:4])
    # the order of the past frames inside the window does not matter
    swapped = frames.clone()
    swapped[[3, 5]] = frames[[5, 3]]
    swapped_means, _ = HAPFI.history_means(swapped, history_length=3)
    assert torch.allclose(swapped_means[6], means[6], atol=1e-6)
    with pytest.raises(InvalidInput):
        HAPFI.history_means(frames, history_length=0)


def test_history_order_does_not_change_the_prediction():
    tokenizer = tiny_tokenizer()
    model = tiny_model("rgb-history", tokenizer)
    rgb, _ = random_frames(model.config, 4)
    with torch.no_grad():
        embeddings = model.encode_frames(rgb, None)
    forward_mean = HAPFI.history_means(embeddings[:3], 3)[0][-1]        # frames 0, 1 -> step 2
    backward_mean = HAPFI.history_means(embeddings[[1, 0, 2]], 3)[0][-1]
    current = (rgb[3:], None)
    a = run(model, tokenizer, TEXTS[:1], HISTORIES[1:], current, forward_mean[None], torch.tensor([2]))
    b = run(model, tokenizer, TEXTS[:1], HISTORIES[1:], current, backward_mean[None], torch.tensor([2]))
    for name in HEADS:
        assert torch.allclose(a[name], b[name], atol=1e-5)


# --- gradients and switches --------------------------------------------------------------------------------

@pytest.mark.parametrize("row", ROWS)
def test_gradient_reaches_every_parameter(row):
    tokenizer = tiny_tokenizer()
    model = tiny_model(row, tokenizer).train()
    config = model.config
    inputs = text_inputs(tokenizer, config, TEXTS[:2], HISTORIES)
    current = history = counts = None
    if config.uses_vision:
        embeddings = model.encode_frames(*random_frames(config, 3))
        current = embeddings[1:]
        if config.uses_visual_history:
            history, counts = embeddings[:2], torch.tensor([0, 1])   # one sample without a past
    targets = torch.tensor([[1, 3, 0], [2, 4, 5]])
    loss = subgoal_loss(model(**inputs, current=current, history=history, history_count=counts), targets)
    loss.backward()
    dead = [name for name, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead, f"no gradient reaches {dead}"
    vision_modules = ("rgb.", "boxes.", "grid.", "fusion1.", "fusion2.", "empty_history")
    names = [name for name, _ in model.named_parameters()]
    if not config.uses_vision:
        assert not [name for name in names if name.startswith(vision_modules)]
    if not config.uses_boxes:
        assert not [name for name in names if name.startswith("boxes.")]
    if not config.uses_visual_history:
        assert "empty_history" not in names


def test_switched_off_inputs_have_no_effect_and_switched_on_ones_do():
    tokenizer = tiny_tokenizer()
    lang = tiny_model("lang", tokenizer)
    with pytest.raises(InvalidInput, match="no camera frames"):
        lang.encode_frames(*random_frames(lang.config, 1))
    inputs = text_inputs(tokenizer, lang.config, TEXTS[:1], HISTORIES[1:])
    with torch.no_grad():
        plain = lang(**inputs)
        given = lang(**inputs, current=torch.randn(1, 196, 32), history=torch.randn(1, 196, 32),
                        history_count=torch.tensor([2]))
    assert all(torch.equal(plain[name], given[name]) for name in HEADS)

    current = tiny_model("current", tokenizer)
    frames = random_frames(current.config, 1)
    without = run(current, tokenizer, TEXTS[:1], [""], frames)
    with_history = run(current, tokenizer, TEXTS[:1], HISTORIES[1:], frames)
    assert all(torch.equal(without[name], with_history[name]) for name in HEADS)

    rgb_history = tiny_model("rgb-history", tokenizer)
    rgb, boxes = random_frames(rgb_history.config, 1)
    with torch.no_grad():
        assert torch.equal(rgb_history.encode_frames(rgb, boxes), rgb_history.encode_frames(rgb, None))

    full = tiny_model("full", tokenizer)
    rgb, boxes = random_frames(full.config, 1)
    past = torch.zeros(1, 196, 32), torch.tensor([0])
    base = run(full, tokenizer, TEXTS[:1], [""], (rgb, boxes), *past)
    changed_boxes = run(full, tokenizer, TEXTS[:1], [""], (rgb, torch.zeros_like(boxes)), *past)
    changed_subgoals = run(full, tokenizer, TEXTS[:1], HISTORIES[1:], (rgb, boxes), *past)
    assert not torch.allclose(base["object"], changed_boxes["object"], atol=1e-6)
    assert not torch.allclose(base["object"], changed_subgoals["object"], atol=1e-6)
    with pytest.raises(InvalidInput, match="box image"):
        full.encode_frames(rgb, None)
    with pytest.raises(InvalidInput, match="visual history"):
        full(**text_inputs(tokenizer, full.config, TEXTS[:1], [""]), current=torch.zeros(1, 196, 32))


def test_optimizer_decays_only_matrices():
    model = tiny_model("full")
    optimizer = model.configure_optimizer(lr=1e-3, weight_decay=0.05)
    decayed, plain = optimizer.param_groups
    assert decayed["weight_decay"] == 0.05 and plain["weight_decay"] == 0.0
    assert all(p.dim() >= 2 for p in decayed["params"]) and all(p.dim() < 2 for p in plain["params"])
    assert len(decayed["params"]) + len(plain["params"]) == len(list(model.parameters()))


def test_pretrained_vit_comes_from_a_local_folder(tmp_path):
    tokenizer = tiny_tokenizer()
    torch.manual_seed(3)
    vit = ViT(ViTSettings(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                          image_size=28, patch_size=2, num_channels=3))
    save_vit_folder(vit, tmp_path / "vit")
    model = tiny_model("rgb-history", tokenizer, pretrained_vit=str(tmp_path / "vit"))
    assert torch.equal(model.rgb.vit.embeddings.patch_embeddings.projection.weight,
                       vit.embeddings.patch_embeddings.projection.weight)
    with pytest.raises(InvalidInput, match="does not match"):
        tiny_model("rgb-history", tokenizer, pretrained_vit=str(tmp_path / "vit"), rgb_mlp=128)
    with pytest.raises(InvalidInput, match="not a local ViT folder"):
        tiny_model("rgb-history", tokenizer, pretrained_vit=str(tmp_path / "nothing"))


def test_full_row_learns_to_read_the_box_image():
    """Two samples that differ only in their detections: the model must fit both labels."""
    tokenizer = tiny_tokenizer()
    model = tiny_model("full", tokenizer, dropout=0.0).train()
    config = model.config
    rgb = torch.rand(1, 3, config.image_size, config.image_size).expand(2, -1, -1, -1)
    boxes = torch.zeros(2, config.image_size, config.image_size, dtype=torch.int64)
    boxes[0, :14, :14] = OBJECT_INDEX["Apple"]
    boxes[1, 14:, 14:] = OBJECT_INDEX["Mug"]
    inputs = text_inputs(tokenizer, config, [TEXTS[2]] * 2, [""] * 2)
    targets = torch.tensor([[1, OBJECT_INDEX["Apple"], 0], [1, OBJECT_INDEX["Mug"], 0]])
    optimizer = model.configure_optimizer(lr=1e-3, weight_decay=0.0)
    for _ in range(80):
        logits = model(**inputs, current=model.encode_frames(rgb, boxes),
                       history=torch.zeros(2, 196, 32), history_count=torch.tensor([0, 0]))
        loss = subgoal_loss(logits, targets)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert logits["object"].argmax(-1).tolist() == targets[:, 1].tolist()
    assert float(loss.detach()) < 0.3
