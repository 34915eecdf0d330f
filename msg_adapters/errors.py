"""One error type for every message that cannot be read or written, so callers catch a single class."""
from __future__ import annotations

from typing import Any


class MessageFieldError(ValueError):
    """A message field holds a value we cannot use; the text names the message, the field and the value."""

    def __init__(self, message_type: str, field: str, value: Any, reason: str) -> None:
        self.message_type = message_type
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"{message_type}.{field} = {_short(value)}: {reason}")


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
