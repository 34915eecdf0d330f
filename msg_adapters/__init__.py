"""The only code that touches ROS message fields: everything else sees numpy frames, boxes and nanoseconds."""
from .errors import MessageFieldError
from .header import copy_header, make_header, stamp_ns, stamp_to_time
from .image import (
    OUTPUT_ENCODINGS,
    SUPPORTED_ENCODINGS,
    ImageFormatError,
    array_to_image,
    compressed_to_rgb,
    frame_of,
    image_to_array,
    image_to_rgb,
    rgb_to_compressed,
    rgb_to_image,
)
from .roi import box_to_roi, roi_to_box
from .text import make_string, string_text

__all__ = [
    "MessageFieldError", "ImageFormatError", "SUPPORTED_ENCODINGS", "OUTPUT_ENCODINGS",
    "make_header", "stamp_ns", "stamp_to_time", "copy_header",
    "image_to_array", "image_to_rgb", "array_to_image", "rgb_to_image", "compressed_to_rgb", "rgb_to_compressed",
    "frame_of", "roi_to_box", "box_to_roi", "make_string", "string_text",
]
