"""The WordPiece tokenizer for instructions and sub-goal histories, trained on the training instructions."""

from __future__ import annotations

import warnings
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, TypeVar

import numpy as np
from tokenizers import AddedToken, Tokenizer, decoders, models, normalizers, pre_tokenizers

from hapfi_ros.errors import InvalidInput
from hapfi_ros.vocab import ACTIONS, EMPTY, OBJECTS, RECEPTACLES

if TYPE_CHECKING:
    import torch

Array = TypeVar("Array", np.ndarray, "torch.Tensor")

PAD, UNK, CLS, SEP = "[PAD]", "[UNK]", "[CLS]", "[SEP]"
SPECIAL_TOKENS: tuple[str, ...] = (PAD, UNK, CLS, SEP)  # ids 0, 1, 2, 3
KEEP_CHOICES: tuple[str, ...] = ("start", "end")
#: Between the goal and the step-by-step instructions in a goal+steps instruction: one token that no ALFRED
#: annotation uses, so the model can tell where the goal ends.
STEPS_SEPARATOR = " | "


class GoalOnlyWarning(UserWarning):
    """A goal+steps model was given the goal without step-by-step instructions (it plans from the goal)."""


def instruction_text(goal: str, steps: Sequence[str], instructions: str) -> str:
    """The instruction I as a model of ``instructions`` (``config.INSTRUCTIONS``) reads it.

    ``goal``: the goal itself; ``goal+steps``: ``goal | step 1 step 2 ...`` (the steps joined by spaces), or the
    goal alone, with a :class:`GoalOnlyWarning` (shown once per process), where there are no steps. Too long a
    text is cut at its end by ``encode_texts`` (``max_instruction_tokens``).
    """
    if instructions == "goal":
        return goal
    if instructions != "goal+steps":
        raise InvalidInput(f"instructions must be goal or goal+steps, got {instructions!r}")
    steps = [step.strip() for step in steps if step.strip()]
    if not steps:
        warnings.warn("a goal+steps planner was given the goal without step-by-step instructions: it plans from "
                      "the goal alone (said once)", GoalOnlyWarning, stacklevel=2)
        return goal
    return goal + STEPS_SEPARATOR + " ".join(steps)


def train_tokenizer(texts: Iterable[str], vocab_size: int = 4000, min_count: int = 2) -> Tokenizer:
    """A lower-casing WordPiece tokenizer trained on ``texts``; [PAD] = 0, [UNK], [CLS], [SEP].

    The vocabulary is the words seen at least ``min_count`` times (most frequent first, up to
    ``vocab_size``) plus every character seen, alone and as a ``##`` continuation, so rare and
    misspelt words fall back to pieces. Counting words, rather than the library's merge trainer,
    whose ties are broken in hash order, makes the same texts give the same tokenizer every run.
    Every action, object and receptacle name is one whole-word token (``PutObject`` -> ``putobject``,
    ``Apple`` -> ``apple``), so the sub-goal history and the instruction share the names' tokens.
    """
    normalizer = normalizers.BertNormalizer(lowercase=True)
    pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    counts: Counter[str] = Counter()
    for text in texts:
        counts.update(word for word, _ in pre_tokenizer.pre_tokenize_str(normalizer.normalize_str(text)))
    characters = sorted({character for word in counts for character in word})
    room = max(0, vocab_size - len(SPECIAL_TOKENS) - 2 * len(characters))
    words = [word for word, count in sorted(counts.items(), key=lambda item: (-item[1], item[0]))
             if count >= min_count and len(word) > 1][:room]
    tokens = [*SPECIAL_TOKENS, *characters, *(f"##{c}" for c in characters), *sorted(words)]
    tokenizer = Tokenizer(models.WordPiece(vocab={token: i for i, token in enumerate(tokens)}, unk_token=UNK))
    tokenizer.normalizer = normalizer
    tokenizer.pre_tokenizer = pre_tokenizer
    tokenizer.decoder = decoders.WordPiece()
    names = sorted({name.lower() for name in ACTIONS + OBJECTS + RECEPTACLES if name != EMPTY})
    tokenizer.add_tokens([AddedToken(name, single_word=True, normalized=True) for name in names])
    return tokenizer


def encode_texts(tokenizer: Tokenizer, texts: Sequence[str], max_tokens: int,
                 keep: str = "start") -> tuple[np.ndarray, np.ndarray]:
    """Texts -> ids (B, max_tokens) int64 and mask (B, max_tokens) bool (numpy; training takes them with
    ``torch.from_numpy``), as ``[CLS] tokens [SEP] [PAD]...``.

    Longer texts are cut to fit: ``keep="start"`` keeps the first tokens (instructions), ``keep="end"``
    the most recent ones (the sub-goal history).
    """
    return pack_token_ids(tokenizer, [encoding.ids for encoding in tokenizer.encode_batch(
        list(texts), add_special_tokens=False)], max_tokens, keep)


def pack_token_ids(tokenizer: Tokenizer, token_ids: Sequence[Sequence[int]], max_tokens: int,
                   keep: str = "start") -> tuple[np.ndarray, np.ndarray]:
    """Each text's token ids (no special tokens) -> ``encode_texts``' ids and mask, cut as ``keep`` says."""
    if keep not in KEEP_CHOICES:
        raise InvalidInput(f"keep must be one of {', '.join(KEEP_CHOICES)}, got {keep!r}")
    if max_tokens < 2:
        raise InvalidInput(f"max_tokens must be at least 2 ([CLS] and [SEP]), got {max_tokens}")
    cls_id, sep_id = tokenizer.token_to_id(CLS), tokenizer.token_to_id(SEP)
    if cls_id is None or sep_id is None or tokenizer.token_to_id(PAD) != 0:
        raise InvalidInput("the tokenizer lacks [CLS]/[SEP] or has [PAD] != 0; make it with train_tokenizer")
    ids = np.zeros((len(token_ids), max_tokens), dtype=np.int64)
    room = max_tokens - 2
    for row, text_ids in enumerate(token_ids):
        body = text_ids[:room] if keep == "start" else text_ids[-room:] if room else []
        tokens = [cls_id, *body, sep_id]
        ids[row, :len(tokens)] = tokens
    return ids, ids != 0


def trim_padding(ids: Array, mask: Array) -> tuple[Array, Array]:
    """Drop the padding columns no row of the batch needs (padding does not change the model's output); numpy
    arrays or torch tensors (training trims cached embeddings)."""
    length = max(int(mask.sum(1).max()), 1) if 0 not in mask.shape else 1
    return ids[:, :length], mask[:, :length]
