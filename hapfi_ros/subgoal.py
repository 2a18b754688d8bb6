"""The sub-goal: action, object and receptacle, its JSON form and its history string."""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object
from hapfi_ros.vocab import ACTION_INDEX, EMPTY, OBJECT_INDEX, RECEPTACLE_INDEX


@dataclass(frozen=True)
class SubGoal:
    """One sub-goal; for ``Navigate`` the object is the destination."""

    action: str
    object: str = EMPTY
    receptacle: str = EMPTY

    def __post_init__(self) -> None:
        if self.action not in ACTION_INDEX:
            raise InvalidInput(f"unknown action {self.action!r}")
        if self.object not in OBJECT_INDEX:
            raise InvalidInput(f"unknown object {self.object!r}")
        if self.receptacle not in RECEPTACLE_INDEX:
            raise InvalidInput(f"unknown receptacle {self.receptacle!r}")

    @property
    def indices(self) -> tuple[int, int, int]:
        """Class indices (action, object, receptacle)."""
        return ACTION_INDEX[self.action], OBJECT_INDEX[self.object], RECEPTACLE_INDEX[self.receptacle]

    def words(self) -> str:
        """This sub-goal in the history string: ``"PutObject Apple Fridge"``; ``empty`` left out."""
        return " ".join(w for w in (self.action, self.object, self.receptacle) if w != EMPTY)

    def to_dict(self, **extra: Any) -> dict[str, Any]:
        """The sub-goal JSON object of the topics; ``extra`` adds keys such as ``episode``, ``step``."""
        return {**extra, "action": self.action, "object": self.object, "receptacle": self.receptacle}

    def to_json(self, **extra: Any) -> str:
        return json.dumps(self.to_dict(**extra))

    @classmethod
    def from_dict(cls, data: Any) -> SubGoal:
        """Read the ``action``/``object``/``receptacle`` keys of a sub-goal JSON object."""
        if not isinstance(data, dict):
            raise InvalidInput(f"a sub-goal must be a JSON object, got {type(data).__name__}")
        fields = {}
        for key, default in (("action", None), ("object", EMPTY), ("receptacle", EMPTY)):
            value = data.get(key, default)
            if not isinstance(value, str):
                raise InvalidInput(f"sub-goal field {key!r} must be a string, got {value!r:.80}")
            fields[key] = value
        return cls(**fields)

    @classmethod
    def from_json(cls, text: str) -> SubGoal:
        return cls.from_dict(read_json_object(text, "sub-goal"))


#: How many refusals a ``refusal_input`` row reads: the most recent ones (``noted_refusals``).
REFUSALS_READ = 4


def noted_refusals(notes: tuple[tuple[SubGoal, str], ...], subgoal: SubGoal,
                   refusal: str | None) -> tuple[tuple[SubGoal, str], ...]:
    """The refusals a ``refusal_input`` row reads once ``subgoal`` was executed (``refusal``: the reason it was
    refused, None where it was carried out): a refusal joins them (the last ``REFUSALS_READ`` kept), an
    interaction carried out clears them, a Navigate carried out keeps them: it does not make what was refused
    possible, and a row that forgot them on every Navigate walked between two receptacles of one class, each
    time told afresh that the object was not there (docs/training.md)."""
    if refusal is not None:
        return (*notes, (subgoal, refusal))[-REFUSALS_READ:]
    return notes if subgoal.action == "Navigate" else ()


def as_words(name: str) -> str:
    """A class name as the words an instruction would use: ``"SaltShaker"`` -> ``"salt shaker"``."""
    return re.sub(r"(?<=[a-z])(?=[A-Z])", " ", name).lower()


def history_parts(history: Iterable[SubGoal], refusals: Sequence[tuple[SubGoal, str]] = ()
                  ) -> Iterator[tuple[SubGoal | tuple[SubGoal, str], str]]:
    """The parts of ``history_string`` in order, each with what it is made from: every sub-goal with its
    ``words()``, then every refusal (sub-goal, reason) as ``"refused PickupObject Knife hand full"``."""
    for subgoal in history:
        yield subgoal, subgoal.words()
    for subgoal, reason in refusals:
        yield (subgoal, reason), f"refused {subgoal.words()} {reason.replace('_', ' ')}".rstrip()


def history_string(history: Iterable[SubGoal], words: bool = False,
                   refusals: Sequence[tuple[SubGoal, str]] = ()) -> str:
    """The sub-goal history S_<n for the language encoder: ``"Navigate Fridge OpenObject Fridge"``, or
    with ``words`` the class names as words (``"navigate fridge open object fridge"``). ``refusals``: refused
    sub-goals with the executor's reason (``refusals.REFUSALS``; those ``noted_refusals`` keeps), read after
    the history (``config.refusal_input``): ``"... refused PickupObject Knife hand full"``."""
    text = " ".join(part for _, part in history_parts(history, refusals))
    return as_words(text) if words else text
