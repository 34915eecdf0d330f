"""What the pipeline accepts from the outside (a prompt, a ROI), checked before it reaches the tracker.

The node's parameters and topics and the replay's bag topics refuse bad input with the same words.
"""
from __future__ import annotations

from mambatrack_ros.tracking.crops import validate_box
from mambatrack_ros.types import Box

DEFAULT_MAX_PROMPT_CHARS = 1000


class InputError(ValueError):
    """A prompt or ROI that is refused; the text says which input and why, and the track goes on unchanged."""


def check_prompt(text: str, max_chars: int = DEFAULT_MAX_PROMPT_CHARS) -> str:
    """The prompt, stripped; empty, over-long or non-printable prompts are refused rather than guessed at."""
    if not isinstance(text, str):
        raise InputError(f"prompt must be a string, got {type(text).__name__}")
    stripped = " ".join(text.split())
    if not stripped:
        raise InputError(f"prompt is empty ({len(text)} characters of whitespace); keeping the current prompt")
    if len(stripped) > max_chars:
        raise InputError(f"prompt has {len(stripped)} characters, more than max_prompt_length={max_chars}; "
                         "keeping the current prompt")
    if not stripped.isprintable():
        raise InputError("prompt contains control characters; keeping the current prompt")
    return stripped


def check_box(box: Box, what: str = "ROI") -> Box:
    """A finite box with positive size (x, y, w, h); its position is checked against the next frame."""
    try:
        return validate_box(box, what)
    except ValueError as err:
        raise InputError(str(err)) from None


def fit_box(box: Box, width: int, height: int) -> Box | None:
    """The part of ``box`` inside a width x height frame, or None when they do not overlap."""
    x, y, w, h = box
    x0, y0, x1, y1 = max(x, 0.0), max(y, 0.0), min(x + w, float(width)), min(y + h, float(height))
    if x1 - x0 < 1.0 or y1 - y0 < 1.0:
        return None
    return (x0, y0, x1 - x0, y1 - y0)
