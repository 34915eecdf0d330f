"""The tracking runtime: crops, the per-frame loop, lost/recover and enhancer gating (no ROS here).

`Tracker` and `TrackResult` are imported on first use: they bring torch, and the command lines that only
parse tracker options (``mambatrack-eval`` with OpenCV peers) should not pay for it.
"""
import importlib
from typing import Any

from mambatrack_ros.tracking.crops import box_to_crop, clip_box, map_box_back, sample_target
from mambatrack_ros.tracking.options import TrackerConfig
from mambatrack_ros.tracking.state import TrackState
from mambatrack_ros.types import Box, EnhanceMode

__all__ = ["Box", "EnhanceMode", "TrackResult", "TrackState", "Tracker", "TrackerConfig", "box_to_crop",
           "clip_box", "map_box_back", "sample_target"]


def __getattr__(name: str) -> Any:
    if name in ("Tracker", "TrackResult"):
        return getattr(importlib.import_module("mambatrack_ros.tracking.tracker"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
