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


def in_range(value: float, *, positive: bool) -> bool:
    """Whether ``value`` is finite and > 0 (``positive``) or >= 0: an inf rate or duration overflows a later
    conversion or waits forever, and nan passes no comparison, so either would fail far from its option.
    """
    return math.isfinite(value) and (value > 0 if positive else value >= 0)


def _number(text: str, positive: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not in_range(value, positive=positive):
        raise argparse.ArgumentTypeError(f"expected a finite number {'>' if positive else '>='} 0, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A rate or a duration: finite and above 0."""
    return _number(text, positive=True)


def non_negative_float(text: str) -> float:
    """A wait that may be none: finite and at least 0."""
    return _number(text, positive=False)
