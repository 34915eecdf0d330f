"""Standard topic names and types in our bags (docs/ARCHITECTURE.md), shared by every bag tool."""
from __future__ import annotations

IMAGE = "/camera/image"
COMPRESSED = "/camera/image/compressed"
PROMPT = "/prompt"
ROI = "/init_roi"
GROUNDTRUTH = "/groundtruth"
DETECTIONS = "/detections"
ENHANCED = "/enhanced_image"
DEBUG = "/debug_image"

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_TYPE)
STRING_TYPE = "std_msgs/msg/String"
ROI_TYPE = "sensor_msgs/msg/RegionOfInterest"
DETECTION_TYPE = "vision_msgs/msg/Detection2D"

GROUNDTRUTH_ID = "groundtruth"
"""Detection2D.id of ground-truth boxes."""
