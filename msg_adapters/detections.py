"""vision_msgs/Detection2D(Array) <-> boxes (vision_msgs >= 4: bbox.center.position, hypothesis.class_id).

Boxes are (x, y, w, h) top-left in source-image pixels; the message carries the centre and size.
"""
from __future__ import annotations

import math
from typing import NamedTuple

from std_msgs.msg import Header
from vision_msgs.msg import (
    BoundingBox2D,
    Detection2D,
    Detection2DArray,
    ObjectHypothesis,
    ObjectHypothesisWithPose,
    Point2D,
    Pose2D,
)

from mambatrack_ros.types import Box

from .errors import MessageFieldError
from .header import copy_header

_T = "vision_msgs/Detection2D"


class TrackedBox(NamedTuple):
    box: Box
    score: float
    class_id: str
    track_id: str


def make_detection(header: Header, box: Box, score: float, class_id: str, track_id: str) -> Detection2D:
    """One detection with the header of its source image, so consumers can time-synchronise on it."""
    x, y, w, h = (float(v) for v in box)
    for name, value in (("bbox.center.position.x", x), ("bbox.center.position.y", y), ("bbox.size_x", w),
                        ("bbox.size_y", h), ("results[0].hypothesis.score", float(score))):
        if not math.isfinite(value):
            raise MessageFieldError(_T, name, value, "must be finite")
    if w < 0 or h < 0:
        raise MessageFieldError(_T, "bbox.size_x" if w < 0 else "bbox.size_y", w if w < 0 else h, "must be >= 0")
    bbox = BoundingBox2D(center=Pose2D(position=Point2D(x=x + w / 2.0, y=y + h / 2.0), theta=0.0), size_x=w, size_y=h)
    hypothesis = ObjectHypothesisWithPose(hypothesis=ObjectHypothesis(class_id=str(class_id), score=float(score)))
    return Detection2D(header=copy_header(header), results=[hypothesis], bbox=bbox, id=str(track_id))


def make_detections(header: Header, box: Box | None, score: float = 0.0, class_id: str = "",
                    track_id: str = "") -> Detection2DArray:
    """The array for one frame: one detection, or none (``box is None``) while lost or not started."""
    detections = [] if box is None else [make_detection(header, box, score, class_id, track_id)]
    return Detection2DArray(header=copy_header(header), detections=detections)


def detection_to_track(det: Detection2D) -> TrackedBox:
    """The box, best hypothesis, and id of one detection (score 0 and empty class when it has no results)."""
    w, h = float(det.bbox.size_x), float(det.bbox.size_y)
    cx, cy = float(det.bbox.center.position.x), float(det.bbox.center.position.y)
    if det.results:
        best = max(det.results, key=lambda r: r.hypothesis.score).hypothesis
        score, class_id = float(best.score), str(best.class_id)
    else:
        score, class_id = 0.0, ""
    return TrackedBox((cx - w / 2.0, cy - h / 2.0, w, h), score, class_id, str(det.id))


def detections_to_tracks(msg: Detection2DArray) -> list[TrackedBox]:
    return [detection_to_track(det) for det in msg.detections]
