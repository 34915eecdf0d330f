"""The only code that touches ROS message fields: everything else sees numpy frames, boxes and nanoseconds."""
from .errors import MessageFieldError
from .header import copy_header, header_of, make_clock, make_header, message_stamp_ns, stamp_ns, stamp_to_time
from .image import (
    OUTPUT_ENCODINGS,
    SUPPORTED_ENCODINGS,
    ImageFormatError,
    array_to_image,
    compressed_to_rgb,
    frame_of,
    image_to_array,
    image_to_rgb,
    parse_scale_16bit,
    rgb_to_compressed,
    rgb_to_image,
)
from .roi import box_to_roi, roi_to_box
from .services import answer, requested_flag
from .text import make_string, string_text

__all__ = [
    "MessageFieldError", "ImageFormatError", "SUPPORTED_ENCODINGS", "OUTPUT_ENCODINGS",
    "make_header", "stamp_ns", "stamp_to_time", "copy_header", "header_of", "message_stamp_ns", "make_clock",
    "image_to_array", "image_to_rgb", "array_to_image", "rgb_to_image", "compressed_to_rgb", "rgb_to_compressed",
    "parse_scale_16bit", "frame_of", "roi_to_box", "box_to_roi", "make_string", "string_text", "answer",
    "requested_flag",
]
