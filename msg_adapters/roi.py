"""sensor_msgs/RegionOfInterest <-> box (x, y, w, h) in source-image pixels."""
from __future__ import annotations

import math

from sensor_msgs.msg import RegionOfInterest

from mambatrack_ros.types import Box

from .errors import MessageFieldError

_T = "sensor_msgs/RegionOfInterest"


def roi_to_box(msg: RegionOfInterest) -> Box:
    """The ROI as a box; a zero-size ROI (the message's "full image" convention) is no target, so it is refused."""
    if msg.width == 0:
        raise MessageFieldError(_T, "width", msg.width, "a target box needs width > 0")
    if msg.height == 0:
        raise MessageFieldError(_T, "height", msg.height, "a target box needs height > 0")
    return (float(msg.x_offset), float(msg.y_offset), float(msg.width), float(msg.height))


def box_to_roi(box: Box) -> RegionOfInterest:
    """Round a box to the integer pixel grid of RegionOfInterest (unsigned, so it must lie at x, y >= 0)."""
    x, y, w, h = (float(v) for v in box)
    for name, value in (("x_offset", x), ("y_offset", y), ("width", w), ("height", h)):
        if not math.isfinite(value) or round(value) < 0:
            raise MessageFieldError(_T, name, value, "must be a finite value >= 0")
    x0, y0 = round(x), round(y)
    return RegionOfInterest(
        x_offset=x0, y_offset=y0, width=max(1, round(x + w) - x0), height=max(1, round(y + h) - y0), do_rectify=False
    )
