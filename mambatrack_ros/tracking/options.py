"""Every tracker option, described once: name, type, default, accepted values and help.

`TrackerConfig` below is the table: each field is one `option(...)` entry, and the config validates itself
from those entries. The front ends derive their own spelling of each option from the same entries, so none
types a name, default or range again:

- the node's ROS parameters (``node/params.py``: name, default, description, constraints, validation;
  ``params/mambatrack.yaml`` is checked against them by a test);
- ``--kebab-case`` options of ``mambatrack-replay`` and ``mambatrack-demo`` (`add_tracker_arguments`,
  `tracker_config_from`; the demo passes them on to its node as parameters);
- ``key=value`` options of ``mambatrack-eval``'s ``mambatrack`` tracker spec (``evaluation/trackers.py``).

Every option is offered on every front end but one: an eval spec takes no ``checkpoint=``, because the
checkpoint is the spec's target (``mambatrack:CKPT``). Training sets only ``enhance_mode`` for validation
(``--val-enhance``): it scores weights under the default tracker, not a tuned one.

Adding an option: one `option(...)` field below, then its use in ``tracking/tracker.py``.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import numbers
import re
from collections.abc import Mapping
from typing import Any

from mambatrack_ros.cli_args import argument_type
from mambatrack_ros.types import ENHANCE_MODES, RUNTIMES, EnhanceMode

__all__ = ["OPTIONS", "Option", "TrackerConfig", "add_tracker_arguments", "option", "tracker_config_from"]

_TYPES: dict[str, type] = {"str": str, "bool": bool, "int": int, "float": float}

SIZE_CALIBRATION_LIMIT = 1.5
"""The largest first-frame size correction ``size_calibration`` takes, either way: a larger error is more likely a
wrong first prediction than a bias."""


@dataclasses.dataclass(frozen=True)
class Option:
    """One option: ``type`` is str, bool, int, float or list (numbers, as many as the default has; the node's
    initial ROI); the accepted values are ``choices`` (strings),
    ``pattern`` (a regex the whole string matches, worded by ``accepts``) or the bounds ``low`` / ``high``
    (``low_open``: strictly above ``low``). Numbers must be finite.
    """

    name: str
    type: type
    default: Any
    help: str
    choices: tuple[str, ...] = ()
    pattern: str = ""
    accepts: str = ""
    low: float | None = None
    high: float | None = None
    low_open: bool = False

    def describe(self) -> str:
        """The accepted values in words (a ROS descriptor's constraints, error messages)."""
        if self.accepts:
            return self.accepts
        if self.choices:
            return "one of " + ", ".join(self.choices)
        words = {str: "a string", bool: "true or false", int: "an integer", float: "a number"}
        if self.type is list:
            return f"{len(self.default)} numbers"
        bounds = self.bounds()
        return words[self.type] + ("" if not bounds else f" in {bounds}" if self.high is not None else f" {bounds}")

    def bounds(self) -> str:
        """A number's range as the parameter file's comments write it: ``[0, 1]``, ``(0, 1]``, ``>= 1``."""
        if self.low is None:
            return ""
        if self.high is None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        return f"{'(' if self.low_open else '['}{self.low:g}, {self.high:g}]"

    def check(self, value: Any, label: str) -> Any:
        """``value`` if it is accepted (an int given for a float option becomes a float), else a ValueError
        naming ``label`` (how the front end calls the option), what is accepted and the value.
        """
        if self._accepted(value):
            convert = {float: float, int: int, list: list}.get(self.type)
            return value if convert is None else convert(value)
        raise ValueError(f"{label} must be {self.describe()}, got {value!r}")

    def parse(self, text: str, label: str) -> Any:
        """The option's value written as text (a command line, an eval spec), checked."""
        if self.type is str:
            return self.check(text, label)
        try:
            value = {"true": True, "false": False}[text.lower()] if self.type is bool else self.type(text)
        except (KeyError, ValueError):
            raise ValueError(f"{label} must be {self.describe()}, got {text!r}") from None
        return self.check(value, label)

    def _accepted(self, value: Any) -> bool:
        if self.type is str:
            return isinstance(value, str) and (not self.choices or value in self.choices) and (
                not self.pattern or re.fullmatch(self.pattern, value, re.DOTALL) is not None)
        if self.type is bool:
            return isinstance(value, bool)
        if self.type is list:
            return isinstance(value, (list, tuple)) and len(value) == len(self.default) and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        numeric = numbers.Integral if self.type is int else numbers.Real  # numpy's scalars too
        if isinstance(value, bool) or not isinstance(value, numeric) or not math.isfinite(value):
            return False
        above = self.low is None or (value > self.low if self.low_open else value >= self.low)
        return above and (self.high is None or value <= self.high)


def option(default: Any, help: str, **accepted: Any) -> Any:
    """A `TrackerConfig` field: its default, help and accepted values (`Option`'s keywords)."""
    return dataclasses.field(default=default, metadata={"help": help, **accepted})


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Everything that tunes the tracker; validated on construction (a ValueError names the field).

    Strings rather than None for "unset", so every field maps onto a ROS parameter.
    """

    checkpoint: str = option("tiny", "The name of shipped weights (tiny: mambatrack_ros/weights/tiny.pt) or a "
                             "checkpoint file path (the paper preset ships none).", pattern=".+",
                             accepts="a shipped weights name or a file path")
    preset: str = option("", "When set, the checkpoint must hold this preset (paper or tiny).")
    device: str = option("auto", "auto (CUDA when available, else CPU), cpu, cuda or cuda:N.",
                         pattern=r"auto|cpu|cuda(:\d+)?", accepts="auto, cpu, cuda or cuda:N")
    runtime: str = option("auto", "What runs the network on the CPU: auto (onnxruntime when installed, else torch), "
                          "torch or onnxruntime (as auto, but a warning when it cannot). The selective scans always "
                          "run in torch's compiled kernel.", choices=RUNTIMES)
    enhance_mode: str = option("auto", "Low-light enhancer: auto (when the search crop is darker than "
                               "enhance_threshold), always or never.", choices=ENHANCE_MODES)
    enhance_threshold: float = option(0.25, "Mean RGB brightness of the search crop, in [0, 1], below which "
                                      "enhance_mode auto runs the enhancer (0.25 = 64/255).", low=0.0, high=1.0)
    score_threshold: float = option(0.3, "Tracker confidence in [0, 1] below which a frame counts as a miss.",
                                    low=0.0, high=1.0)
    lost_frames: int = option(5, "Consecutive misses after which the target is reported lost.", low=1)
    score_relative: float = option(0.0, "A frame is also a miss when its score is under this share, in [0, 1], of "
                                   "the track's own confident score (a running mean of its found frames' "
                                   "scores); 0 = off, score_threshold alone.", low=0.0, high=1.0)
    template_factor: float = option(2.0, "Template crop side as a multiple of the target side.",
                                    low=0.0, low_open=True)
    search_factor: float = option(4.0, "Search crop side as a multiple of the target side.", low=0.0, low_open=True)
    lost_search_factor: float = option(6.0, "Search factor while lost, around the last confident box, with no "
                                       "cosine window; at least search_factor.", low=0.0, low_open=True)
    min_box_size: float = option(4.0, "Smallest box side in pixels after clipping; small, since night UAV "
                                 "targets shrink to a few pixels (OSTrack's clip margin of 10 capped them).",
                                 low=0.0, low_open=True)
    size_rate: float = option(1.0, "Share of the predicted box-size change applied per frame, in (0, 1]; "
                              "1 = OSTrack (no damping).", low=0.0, high=1.0, low_open=True)
    size_calibration: float = option(1.0, "At start the tracker searches the first frame around the given box and "
                                     "scales every later reported box's width and height by (given / predicted) to "
                                     f"this power, each ratio within [1/{SIZE_CALIBRATION_LIMIT:g}, "
                                     f"{SIZE_CALIBRATION_LIMIT:g}]: the network's size bias on this target, undone "
                                     "in what it reports (the crops follow its own boxes); 0 = off. Applies from "
                                     "the next start.", low=0.0, high=1.0)
    redetect_windows: int = option(2, "While lost, windows of the whole frame searched per frame (batched, "
                                   "round-robin, at the last confident scale); 0 = off. The state reads "
                                   "redetecting.", low=0)
    redetect_interval: int = option(1, "Once the windows have searched the whole frame without a confirmed "
                                    "candidate, they are searched on every N-th lost frame only (the search "
                                    "around the last confident box runs every frame): a long loss costs fewer "
                                    "network passes, and recovery is slower; 1 = every frame.", low=1)
    redetect_crops: int = option(2, "Most network crops a lost frame searches, the search around the last "
                                 "confident box included; under 1 + redetect_windows the frames alternate between "
                                 "that search and windows. 1 costs what a tracked frame costs, for a live camera "
                                 "whose rate the tracker only just keeps (recovery is slower); 0 = no cap.", low=0)
    redetect_threshold: float = option(0.5, "Score in [0, 1] a re-detection window must reach to become a "
                                       "candidate, and again to confirm it (score_threshold if higher).",
                                       low=0.0, high=1.0)
    redetect_confirm_frames: int = option(1, "Frames in a row a re-detected candidate must score again before "
                                          "the track resumes.", low=1)

    def __post_init__(self) -> None:
        for opt in OPTIONS.values():
            object.__setattr__(self, opt.name, opt.check(getattr(self, opt.name), f"TrackerConfig.{opt.name}"))
        object.__setattr__(self, "enhance_mode", EnhanceMode(self.enhance_mode))
        if self.lost_search_factor < self.search_factor:
            raise ValueError(
                f"TrackerConfig.lost_search_factor ({self.lost_search_factor}) must be at least "
                f"search_factor ({self.search_factor}): the search widens while lost"
            )

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> TrackerConfig:
        """Build from a mapping (e.g. ROS parameters); an unknown key is a ValueError naming it."""
        unknown = sorted(set(values) - set(OPTIONS))
        if unknown:
            raise ValueError(f"unknown TrackerConfig field(s) {unknown}; known: {sorted(OPTIONS)}")
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (the enhance mode as its string), as the front ends take them."""
        return {name: (str(v) if isinstance(v, EnhanceMode) else v)
                for name, v in ((name, getattr(self, name)) for name in OPTIONS)}

    def replace(self, **changes: Any) -> TrackerConfig:
        """A copy with ``changes`` applied and validated again."""
        return dataclasses.replace(self, **changes)


OPTIONS: dict[str, Option] = {f.name: Option(f.name, _TYPES[str(f.type)], f.default, **f.metadata)
                              for f in dataclasses.fields(TrackerConfig)}
"""Every tracker option by name, in the order of `TrackerConfig`'s fields."""


def add_tracker_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--checkpoint``, ``--enhance-mode``, ... : one command-line option per tracker option."""
    for opt in OPTIONS.values():
        parser.add_argument("--" + opt.name.replace("_", "-"), dest=opt.name, default=opt.default,
                            type=_argument_type(opt), choices=opt.choices or None, metavar=_metavar(opt),
                            help=opt.help.replace("%", "%%") + " (default: %(default)s)")


def tracker_config_from(args: argparse.Namespace) -> TrackerConfig:
    """The config the options of `add_tracker_arguments` give."""
    return TrackerConfig(**{name: getattr(args, name) for name in OPTIONS})


def _argument_type(opt: Option) -> Any:
    return argument_type(lambda text: opt.parse(text, "value"), opt.type.__name__)


def _metavar(opt: Option) -> str | None:
    return None if opt.choices else opt.name.upper()
