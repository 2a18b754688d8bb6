"""The one JSON-object reader: the object, or the caller's error type naming what was read and why."""

from __future__ import annotations

import pytest

from hapfi_ros.alfred.bags import BagError
from hapfi_ros.errors import InvalidInput
from hapfi_ros.jsonio import read_json_object


def test_an_object_is_returned_from_text_or_bytes() -> None:
    assert read_json_object('{"a": [1, 2]}', "x") == {"a": [1, 2]}
    assert read_json_object(b'{"a": 1}', "x") == {"a": 1}


@pytest.mark.parametrize("text, message", [
    ("{oops", "episode message is not valid JSON"),
    ("[1, 2]", "episode message must be a JSON object, got list"),
    ("3", "must be a JSON object, got int"),
    (b"\xff\xfe{", "is not valid JSON"),
    ("[" * 100000 + "]" * 100000, "is not valid JSON"),
])
def test_anything_else_is_invalid_input_saying_what_and_why(text, message) -> None:
    with pytest.raises(InvalidInput, match=message):
        read_json_object(text, "episode message")


def test_the_callers_error_type_is_kept() -> None:
    with pytest.raises(BagError, match="bag b: topic message must be a JSON object"):
        read_json_object("[]", "bag b: topic message", BagError)
