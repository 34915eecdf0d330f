"""Argument types the commands share.

argparse prints an ArgumentTypeError's own words, and for a ValueError only "invalid <type> value: '...'", so every
parser with something to say about a bad value goes through `argument_type`, and every number is checked by
`int_range`, `number_range` or `checked` with words that say what is accepted.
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


def in_range(value: float, *, positive: bool) -> bool:
    """Whether ``value`` is finite and > 0 (``positive``) or >= 0: an inf rate or duration overflows a later
    conversion or waits forever, and nan passes no comparison, so either would fail far from its option.
    """
    return math.isfinite(value) and (value > 0 if positive else value >= 0)


def checked(convert: Callable[[str], T], accepted: Callable[[T], bool], words: str, name: str) -> Callable[[str], T]:
    """An argparse type: ``convert`` the text, keep it if ``accepted``; else "expected <words>, got '<text>'"."""
    def parse(text: str) -> T:
        try:
            value = convert(text)
        except ValueError:
            value = None
        if value is None or not accepted(value):
            raise ValueError(f"expected {words}, got {text!r}")
        return value

    return argument_type(parse, name)


def int_range(low: int, high: int | None = None) -> Callable[[str], int]:
    """An integer in [low, high] (no upper bound when None): a count, a size."""
    words = f"an integer >= {low}" if high is None else f"an integer from {low} to {high}"
    return checked(int, lambda v: v >= low and (high is None or v <= high), words, "integer")


def number_range(low: float, high: float = math.inf, *, low_open: bool = False) -> Callable[[str], float]:
    """A finite number in [low, high] (``low_open``: above ``low``): a rate, a duration, a probability."""
    words = ("a finite number " + (f"{'>' if low_open else '>='} {low:g}" if high == math.inf
                                   else f"in {'(' if low_open else '['}{low:g}, {high:g}]"))
    return checked(float, lambda v: math.isfinite(v) and (v > low if low_open else v >= low) and v <= high,
                    words, "number")


positive_int = int_range(1)
positive_float = number_range(0.0, low_open=True)
non_negative_float = number_range(0.0)
