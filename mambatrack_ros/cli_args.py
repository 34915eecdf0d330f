"""Argument types the commands share.

argparse prints an ArgumentTypeError's own words, and for a ValueError only "invalid <type> value: '...'", so every
parser with something to say about a bad value goes through `argument_type`.
"""
from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def argument_type(parse: Callable[[str], T], name: str) -> Callable[[str], T]:
    """``parse`` as an argparse ``type``: its ValueError's text becomes the command's error message."""
    def checked(text: str) -> T:
        try:
            return parse(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    checked.__name__ = name  # argparse names the type in the messages it writes itself
    return checked


def positive_int(text: str) -> int:
    """A count such as ``--max-frames``: 0 or a negative number would mean nothing, so it is refused."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A rate or a duration: finite and above 0 (``inf`` and ``nan`` parse as floats, and mean nothing here)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value
