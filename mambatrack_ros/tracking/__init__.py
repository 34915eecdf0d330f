"""The tracking runtime: crops, the per-frame loop, lost/recover and enhancer gating (no ROS here)."""
from mambatrack_ros.tracking.crops import Box, box_to_crop, clip_box, map_box_back, sample_target
from mambatrack_ros.tracking.gating import EnhanceMode
from mambatrack_ros.tracking.state import TrackState
from mambatrack_ros.tracking.tracker import Tracker, TrackerConfig, TrackResult

__all__ = ["Box", "EnhanceMode", "TrackResult", "TrackState", "Tracker", "TrackerConfig", "box_to_crop",
           "clip_box", "map_box_back", "sample_target"]
