"""The one reader of JSON objects: from a topic, a bag, a checkpoint, a data file or the command line."""

from __future__ import annotations

import json
from typing import Any

from hapfi_ros.errors import InvalidInput


def read_json_object(text: str | bytes, what: str, error: type[InvalidInput] = InvalidInput) -> dict[str, Any]:
    """The JSON object in ``text``; else ``error`` (``InvalidInput`` or a module's own subclass) saying that
    ``what`` is not valid JSON or holds no object."""
    try:
        value = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as problem:
        raise error(f"{what} is not valid JSON ({problem})") from None
    if not isinstance(value, dict):
        raise error(f"{what} must be a JSON object, got {type(value).__name__}")
    return value
