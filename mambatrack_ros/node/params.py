"""The node's parameters: names, defaults, descriptions and one validation shared by start-up and run time.

Every value is checked here, so a bad YAML file stops the node at start with the parameter's name, and a bad
``ros2 param set`` is rejected with the same reason while the node keeps its old value.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from mambatrack_ros.node.pipeline import DEFAULT_MAX_PROMPT_CHARS, InputError, check_box, check_prompt
from mambatrack_ros.node.qos import RELIABILITY
from mambatrack_ros.tracking.tracker import TrackerConfig

Box = tuple[float, float, float, float]

_TRACKER = TrackerConfig()  # the tracker's own defaults, so node and library cannot drift apart
# name -> (default, description). Numbers accept ints and floats, so "threshold: 0" in YAML is fine.
PARAMETERS: dict[str, tuple[Any, str]] = {
    "checkpoint": (_TRACKER.checkpoint, "Checkpoint: a preset name (mambatrack_ros/weights/<name>.pt) or a file path."),
    "preset": (_TRACKER.preset, "When set, the checkpoint must hold this preset (paper or tiny)."),
    "device": (_TRACKER.device, "auto (CUDA when present), cpu, cuda or cuda:N."),
    "enhance_mode": (_TRACKER.enhance_mode, "Low-light enhancer: auto (when the search crop is dark), always or never."),
    "enhance_threshold": (_TRACKER.enhance_threshold, "Crop brightness in [0, 1] below which enhance_mode auto runs the enhancer."),
    "score_threshold": (_TRACKER.score_threshold, "Tracker confidence in [0, 1] below which a frame counts as a miss."),
    "lost_frames": (_TRACKER.lost_frames, "Consecutive misses after which the target is reported lost (>= 1)."),
    "size_rate": (_TRACKER.size_rate, "Share of the predicted box-size change applied per frame, in (0, 1]; 1 = none damped."),
    "redetect_windows": (_TRACKER.redetect_windows, "While lost, windows of the whole frame searched per frame; 0 = off."),
    "redetect_threshold": (_TRACKER.redetect_threshold, "Score in [0, 1] re-detection needs (score_threshold if higher)."),
    "redetect_confirm_frames": (_TRACKER.redetect_confirm_frames, "Frames a re-detected target must score again (>= 1)."),
    "image_reliability": ("best_effort", "QoS reliability of image subscriptions: best_effort or reliable."),
    "subscribe_compressed": (False, "Also subscribe to image/compressed (sensor_msgs/CompressedImage)."),
    "initial_roi": ([0.0, 0.0, 0.0, 0.0], "x, y, w, h in pixels to start on the first frame; all zero = none."),
    "initial_prompt": ("", "Prompt used until one arrives on the prompt topic; empty = none."),
    "max_prompt_length": (DEFAULT_MAX_PROMPT_CHARS, "Longest prompt accepted, in characters."),
    "publish_debug_image": (True, "Publish debug_image (only computed while someone subscribes)."),
    "publish_enhanced_image": (True, "Publish enhanced_image (only computed while someone subscribes)."),
    "enabled": (True, "Process images; the enable service sets this too."),
    "diagnostics_period": (1.0, "Seconds between /diagnostics messages (> 0)."),
    "threads": (0, "torch and OpenCV threads of the worker, >= 0; 0 = every CPU the node may use (1 if OMP_WAIT_POLICY "
                   "is not PASSIVE). Read at start only."),
}
TRACKER_FIELDS = ("checkpoint", "preset", "device", "enhance_mode", "enhance_threshold", "score_threshold",
                  "lost_frames", "size_rate", "redetect_windows", "redetect_threshold", "redetect_confirm_frames")


@dataclass(frozen=True)
class NodeSettings:
    tracker: TrackerConfig
    image_reliability: str
    subscribe_compressed: bool
    initial_roi: Box | None
    initial_prompt: str
    max_prompt_length: int
    publish_debug_image: bool
    publish_enhanced_image: bool
    enabled: bool
    diagnostics_period: float
    threads: int


def _string(values: dict[str, Any], name: str) -> str:
    value = values[name]
    if not isinstance(value, str):
        raise ValueError(f"parameter {name} must be a string, got {value!r}")
    return value


def _bool(values: dict[str, Any], name: str) -> bool:
    value = values[name]
    if not isinstance(value, bool):
        raise ValueError(f"parameter {name} must be true or false, got {value!r}")
    return value


def _number(values: dict[str, Any], name: str) -> float:
    value = values[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"parameter {name} must be a finite number, got {value!r}")
    return float(value)


def _integer(values: dict[str, Any], name: str, low: int) -> int:
    value = values[name]
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"parameter {name} must be an integer >= {low}, got {value!r}")
    return value


def _roi(values: dict[str, Any]) -> Box | None:
    value = values["initial_roi"]
    if not isinstance(value, (list, tuple)) or len(value) != 4 or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise ValueError(f"parameter initial_roi must be 4 numbers [x, y, w, h], got {value!r}")
    if all(v == 0 for v in value):
        return None
    try:
        return check_box(tuple(value), "parameter initial_roi")
    except InputError as err:
        raise ValueError(str(err)) from None


def settings_from_values(values: dict[str, Any]) -> NodeSettings:
    """Validate a complete set of parameter values; a ValueError names the parameter and the value."""
    reliability = _string(values, "image_reliability")
    if reliability not in RELIABILITY:
        raise ValueError(f"parameter image_reliability must be one of {list(RELIABILITY)}, got {reliability!r}")
    try:
        tracker = TrackerConfig(
            checkpoint=_string(values, "checkpoint"), preset=_string(values, "preset"),
            device=_string(values, "device"), enhance_mode=_string(values, "enhance_mode"),
            enhance_threshold=_number(values, "enhance_threshold"), score_threshold=_number(values, "score_threshold"),
            lost_frames=_integer(values, "lost_frames", 1), size_rate=_number(values, "size_rate"),
            redetect_windows=_integer(values, "redetect_windows", 0),
            redetect_threshold=_number(values, "redetect_threshold"),
            redetect_confirm_frames=_integer(values, "redetect_confirm_frames", 1))
    except ValueError as err:
        raise ValueError(str(err).replace("TrackerConfig.", "parameter ")) from None
    max_prompt = _integer(values, "max_prompt_length", 1)
    prompt = _string(values, "initial_prompt")
    if prompt:
        try:
            prompt = check_prompt(prompt, max_prompt)
        except InputError as err:
            raise ValueError(f"parameter initial_prompt: {err}") from None
    period = _number(values, "diagnostics_period")
    if period <= 0:
        raise ValueError(f"parameter diagnostics_period must be > 0 seconds, got {period!r}")
    return NodeSettings(
        tracker=tracker, image_reliability=reliability, subscribe_compressed=_bool(values, "subscribe_compressed"),
        initial_roi=_roi(values), initial_prompt=prompt, max_prompt_length=max_prompt,
        publish_debug_image=_bool(values, "publish_debug_image"),
        publish_enhanced_image=_bool(values, "publish_enhanced_image"), enabled=_bool(values, "enabled"),
        diagnostics_period=period, threads=_integer(values, "threads", 0))
