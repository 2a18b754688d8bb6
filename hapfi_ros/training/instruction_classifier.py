"""The FILM-style baseline's instruction classifier: task type and arguments from the instruction alone.

A fastText-style model: the mean embedding of the instruction's word unigrams and bigrams (a
vocabulary built from ALFRED train instructions), one hidden layer, and one softmax head per
field of ``LABEL_FIELDS`` (labels from ``traj_data.json``'s ``task_type`` and ``pddl_params``;
``empty`` where a task has no such argument). Saved as ``model.safetensors`` + ``config.json``.
"""

from __future__ import annotations

import json
import random
import re
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from hapfi_ros.alfred.trajectories import Episode
from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.vocab import CANONICAL_NAME, EMPTY

LABEL_FIELDS = ("task_type", "object_target", "parent_target", "mrecep_target", "object_sliced")
MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
WORD = re.compile(r"[a-z0-9]+")


def ngrams(text: str) -> list[str]:
    """Lower-case word unigrams and bigrams of an instruction."""
    words = WORD.findall(text.lower())
    return words + [f"{first} {second}" for first, second in zip(words, words[1:], strict=False)]


def episode_labels(episode: Episode) -> dict[str, str]:
    """The five labels of an episode, from its task type and ``pddl_params``."""
    params = episode.pddl_params
    labels = {"task_type": episode.task_type, "object_sliced": "true" if params.get("object_sliced") else "false"}
    for field in ("object_target", "parent_target", "mrecep_target"):
        value = str(params.get(field) or "")
        labels[field] = CANONICAL_NAME.get(value.lower(), value) if value else EMPTY
    return labels


class InstructionClassifier(nn.Module):
    """Bag of n-grams -> hidden layer -> one head per label field."""

    def __init__(self, vocabulary: Sequence[str], labels: dict[str, Sequence[str]], dim: int = 64,
                 hidden: int = 128, dropout: float = 0.2) -> None:
        super().__init__()
        missing = [field for field in LABEL_FIELDS if not labels.get(field)]
        if missing:
            raise InvalidInput(f"classifier labels missing for {missing}")
        self.vocabulary = list(vocabulary)
        self.index = {gram: i for i, gram in enumerate(self.vocabulary)}
        self.labels = {field: list(labels[field]) for field in LABEL_FIELDS}
        self.config = {"dim": dim, "hidden": hidden, "dropout": dropout}
        self.embedding = nn.EmbeddingBag(len(self.vocabulary), dim, mode="mean")
        self.body = nn.Sequential(nn.Dropout(dropout), nn.Linear(dim, hidden), nn.ReLU(), nn.Dropout(dropout))
        self.heads = nn.ModuleDict({field: nn.Linear(hidden, len(self.labels[field])) for field in LABEL_FIELDS})

    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat n-gram ids and bag offsets for ``EmbeddingBag``; unknown n-grams are dropped."""
        ids: list[int] = []
        offsets: list[int] = []
        for text in texts:
            offsets.append(len(ids))
            ids.extend(self.index[gram] for gram in ngrams(text) if gram in self.index)
        return torch.tensor(ids, dtype=torch.long), torch.tensor(offsets, dtype=torch.long)

    def forward(self, ids: torch.Tensor, offsets: torch.Tensor) -> dict[str, torch.Tensor]:
        features = self.body(self.embedding(ids, offsets))
        return {field: head(features) for field, head in self.heads.items()}

    @torch.no_grad()
    def predict(self, texts: Sequence[str]) -> list[dict[str, dict[str, float]]]:
        """Per instruction, per field, the probability of each label."""
        was_training = self.training
        self.eval()
        logits = self(*self.encode(texts))
        self.train(was_training)
        probabilities = {field: torch.softmax(value, dim=-1).tolist() for field, value in logits.items()}
        return [{field: dict(zip(self.labels[field], probabilities[field][row], strict=True))
                 for field in LABEL_FIELDS} for row in range(len(texts))]

    def save(self, folder: str | Path, training: dict | None = None) -> None:
        """Write ``model.safetensors`` and ``config.json`` (vocabulary, labels, sizes, how it was trained)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        save_file({name: tensor.contiguous() for name, tensor in self.state_dict().items()}, folder / MODEL_FILE)
        config = {"model": "bag-of-ngrams instruction classifier", **self.config, "labels": self.labels,
                  "vocabulary": self.vocabulary, "training": training or {}}
        (folder / CONFIG_FILE).write_text(json.dumps(config, indent=1) + "\n")

    @classmethod
    def load(cls, folder: str | Path) -> InstructionClassifier:
        folder = Path(folder)
        for name in (CONFIG_FILE, MODEL_FILE):
            if not (folder / name).is_file():
                raise FileNotFoundError(f"{folder / name} not found: an instruction classifier folder holds "
                                        f"{CONFIG_FILE} and {MODEL_FILE} (make one with `hapfi train-baseline`)")
        try:
            config = read_json_object((folder / CONFIG_FILE).read_text(), str(folder / CONFIG_FILE))
            model = cls(config["vocabulary"], config["labels"], config["dim"], config["hidden"], config["dropout"])
        except (KeyError, TypeError) as error:
            raise InvalidInput(f"{folder / CONFIG_FILE}: not an instruction classifier config ({error!r})") from None
        try:
            model.load_state_dict(load_file(folder / MODEL_FILE))
        except RuntimeError as error:
            raise InvalidInput(f"{folder / MODEL_FILE} does not match {CONFIG_FILE}: {error}") from None
        model.eval()
        return model


def split_holdout(episodes: Sequence[Episode], fraction: float, seed: int) -> tuple[list[Episode], list[Episode]]:
    """Split by trajectory (all annotations of a task stay together): (training, held out)."""
    task_ids = sorted({episode.task_id for episode in episodes})
    random.Random(seed).shuffle(task_ids)
    held = set(task_ids[:max(1, round(fraction * len(task_ids)))]) if fraction > 0 else set()
    return ([episode for episode in episodes if episode.task_id not in held],
            [episode for episode in episodes if episode.task_id in held])


def accuracy(model: InstructionClassifier, episodes: Sequence[Episode]) -> dict[str, float]:
    """Per-field accuracy (%) and ``all`` (every field right) on ``episodes``."""
    predictions = model.predict([episode.instruction for episode in episodes])
    right = Counter()
    for episode, prediction in zip(episodes, predictions, strict=True):
        truth = episode_labels(episode)
        flags = [max(prediction[field], key=prediction[field].get) == truth[field] for field in LABEL_FIELDS]
        right.update(field for field, flag in zip(LABEL_FIELDS, flags, strict=True) if flag)
        right["all"] += all(flags)
    return {key: round(100.0 * right[key] / max(len(episodes), 1), 2) for key in (*LABEL_FIELDS, "all")}


def train_classifier(episodes: Sequence[Episode], epochs: int = 20, seed: int = 0, holdout_fraction: float = 0.1,
                     min_count: int = 2, batch_size: int = 64, learning_rate: float = 3e-3,
                     log: Callable[[str], None] = print) -> tuple[InstructionClassifier, dict]:
    """Train on ``episodes`` (ALFRED train), keeping the epoch best on a held-out slice of them.

    Returns the model and a record of the training (sizes, seed, per-epoch held-out accuracy).
    """
    if epochs < 1:
        raise InvalidInput(f"epochs must be at least 1, got {epochs}")
    if not episodes:
        raise InvalidInput("no training episodes")
    torch.manual_seed(seed)
    started = time.monotonic()
    training, held_out = split_holdout(episodes, holdout_fraction, seed)
    counts = Counter(gram for episode in training for gram in set(ngrams(episode.instruction)))
    vocabulary = sorted(gram for gram, count in counts.items() if count >= min_count)
    labels = {field: sorted({episode_labels(episode)[field] for episode in training}) for field in LABEL_FIELDS}
    model = InstructionClassifier(vocabulary, labels)
    targets = {field: torch.tensor([model.labels[field].index(episode_labels(episode)[field])
                                    for episode in training]) for field in LABEL_FIELDS}
    optimizer = torch.optim.AdamW(model.parameters(), lr=learning_rate, weight_decay=1e-4)
    loss_function = nn.CrossEntropyLoss()
    order = list(range(len(training)))
    shuffler = random.Random(seed)
    history: list[dict] = []
    best_score, best_state = -1.0, None
    for epoch in range(1, epochs + 1):
        model.train()
        shuffler.shuffle(order)
        total_loss = 0.0
        for start in range(0, len(order), batch_size):
            batch = order[start:start + batch_size]
            logits = model(*model.encode([training[i].instruction for i in batch]))
            loss = sum(loss_function(logits[field], targets[field][batch]) for field in LABEL_FIELDS)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total_loss += loss.item() * len(batch)
        scores = accuracy(model, held_out) if held_out else accuracy(model, training)
        history.append({"epoch": epoch, "loss": round(total_loss / len(training), 4), "held_out": scores})
        log(f"epoch {epoch}/{epochs}  loss {total_loss / len(training):.4f}  held-out all-right {scores['all']:.2f}%  "
            + "  ".join(f"{field} {scores[field]:.1f}" for field in LABEL_FIELDS))
        if scores["all"] > best_score:
            best_score, best_state = scores["all"], {k: v.clone() for k, v in model.state_dict().items()}
    model.load_state_dict(best_state)
    model.eval()
    best = max(history, key=lambda row: row["held_out"]["all"])
    record = {"episodes": len(training), "held_out_episodes": len(held_out), "held_out_fraction": holdout_fraction,
              "seed": seed, "epochs": epochs, "best_epoch": best["epoch"], "held_out": best["held_out"],
              "vocabulary": len(vocabulary), "min_count": min_count, "batch_size": batch_size,
              "learning_rate": learning_rate, "seconds": round(time.monotonic() - started, 1), "history": history}
    return model, record
