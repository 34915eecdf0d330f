"""The node's parameters: the tracker's options (``tracking/options.py``) and the node's own, with one
validation shared by start-up and run time.

Every value is checked here, so a bad YAML file stops the node at start with the parameter's name, and a bad
``ros2 param set`` is rejected with the same reason while the node keeps its old value.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import ParameterDescriptor

from mambatrack_ros.node.qos import RELIABILITY
from mambatrack_ros.pipeline import DEFAULT_MAX_PROMPT_CHARS, InputError, check_box, check_prompt
from mambatrack_ros.tracking.options import OPTIONS, Option, TrackerConfig
from mambatrack_ros.types import Box
from msg_adapters import parse_scale_16bit

_NODE_OPTIONS = (
    Option("image_reliability", str, "best_effort", "QoS reliability of image subscriptions: best_effort "
           "(matches any camera) or reliable (lossless bag playback).", choices=tuple(RELIABILITY)),
    Option("subscribe_compressed", bool, False, "Also subscribe to image/compressed (sensor_msgs/CompressedImage)."),
    Option("scale_16bit", str, "auto", "How 16-bit images (mono16, 16UC1, rgb16, ..., 16-bit PNG) become 8-bit: auto "
           "(each frame between its 1st and 99th percentile, as a thermal camera's AGC), full (0-65535 onto 0-255) or "
           "LO,HI (a fixed range of counts, e.g. 7000,9000 for a radiometric camera).",
           accepts="auto, full or LO,HI (0 <= LO < HI <= 65535)"),
    Option("initial_roi", list, [0.0, 0.0, 0.0, 0.0], "x, y, w, h in pixels to start on the first frame; all "
           "zero = none.", accepts="4 numbers [x, y, w, h]"),
    Option("initial_prompt", str, "", "Prompt used until one arrives on the prompt topic; empty = none."),
    Option("max_prompt_length", int, DEFAULT_MAX_PROMPT_CHARS, "Longest prompt accepted, in characters.", low=1),
    Option("publish_debug_image", bool, True, "Publish debug_image (only computed while someone subscribes)."),
    Option("publish_enhanced_image", bool, True, "Publish enhanced_image (only computed while someone subscribes)."),
    Option("enabled", bool, True, "Process images; the enable service sets this too."),
    Option("diagnostics_period", float, 1.0, "Seconds between /diagnostics messages, at least 0.1 (shorter ones "
           "take the tracker's time: at 1e-6 s its rate fell to an eighth).", low=0.1),
    Option("threads", int, 0, "torch, onnxruntime and OpenCV threads of the worker; 0 = 1 (the tracker's ops are "
           "small: on 2 cores one thread ran 1.2-1.5x faster than two). Read at start only.", low=0),
)
PARAMETERS: dict[str, Option] = {**OPTIONS, **{opt.name: opt for opt in _NODE_OPTIONS}}
"""Every parameter the node declares, by name: the tracker's options first, then the node's own."""


def descriptor(opt: Option) -> ParameterDescriptor:
    """The ROS descriptor of a parameter (``ros2 param describe``). Numbers accept ints and floats, so
    "threshold: 0" in YAML is fine, hence dynamic typing; the checks are ours (`settings_from_values`).
    """
    return ParameterDescriptor(description=opt.help, additional_constraints=opt.describe(), dynamic_typing=True)


@dataclass(frozen=True)
class NodeSettings:
    tracker: TrackerConfig
    image_reliability: str
    subscribe_compressed: bool
    scale_16bit: tuple[int, int] | None
    """The fixed range of counts, None = per frame (`msg_adapters.parse_scale_16bit`)."""
    initial_roi: Box | None
    initial_prompt: str
    max_prompt_length: int
    publish_debug_image: bool
    publish_enhanced_image: bool
    enabled: bool
    diagnostics_period: float
    threads: int


def _roi(value: list[float]) -> Box | None:
    if all(v == 0 for v in value):
        return None
    try:
        return check_box(tuple(value), "parameter initial_roi")
    except InputError as err:
        raise ValueError(str(err)) from None


def _scale_16bit(text: str) -> tuple[int, int] | None:
    try:
        return parse_scale_16bit(text)
    except ValueError as err:
        raise ValueError(f"parameter scale_16bit: {err}") from None


def settings_from_values(values: dict[str, Any]) -> NodeSettings:
    """Validate a complete set of parameter values; a ValueError names the parameter and the value."""
    checked = {name: opt.check(values[name], f"parameter {name}") for name, opt in PARAMETERS.items()}
    try:
        tracker = TrackerConfig(**{name: checked[name] for name in OPTIONS})
    except ValueError as err:
        raise ValueError(str(err).replace("TrackerConfig.", "parameter ")) from None
    prompt = checked["initial_prompt"]
    if prompt:
        try:
            prompt = check_prompt(prompt, checked["max_prompt_length"])
        except InputError as err:
            raise ValueError(f"parameter initial_prompt: {err}") from None
    own = {opt.name: checked[opt.name] for opt in _NODE_OPTIONS}
    return NodeSettings(**{**own, "tracker": tracker, "initial_roi": _roi(own["initial_roi"]),
                           "scale_16bit": _scale_16bit(own["scale_16bit"]),
                           "initial_prompt": prompt})
