"""sensor_msgs/Image and CompressedImage <-> numpy.

Reading goes through one zero-copy view of ``msg.data`` (``np.frombuffer`` on the message's array.array),
honouring ``step`` padding and ``is_bigendian``; only a colour conversion or a byte swap copies. Writing
fills ``msg.data`` with one ``frombytes`` memcpy: assigning ``bytes`` through the generated property is the
slow path that ROS users keep hitting (rosidl_python#156).
"""
from __future__ import annotations

import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import cv2
import numpy as np
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from .errors import MessageFieldError

_IMG = "sensor_msgs/Image"
_CIMG = "sensor_msgs/CompressedImage"


class ImageFormatError(MessageFieldError):
    """An Image or CompressedImage that cannot be converted; names the field and the value."""


@dataclass(frozen=True)
class _Spec:
    channels: int  # values per pixel in the native array (2 for packed YUV 4:2:2)
    depth: int  # bytes per value
    to_rgb: int | None  # cv2 colour code to RGB, None when already RGB


# OpenCV names Bayer patterns by the 2x2 block starting at (1, 1), ROS by the one at (0, 0):
# ROS rggb is OpenCV BayerBG, and so on (cv_bridge uses the same table).
_SPECS: dict[str, _Spec] = {
    "rgb8": _Spec(3, 1, None),
    "bgr8": _Spec(3, 1, cv2.COLOR_BGR2RGB),
    "rgba8": _Spec(4, 1, cv2.COLOR_RGBA2RGB),
    "bgra8": _Spec(4, 1, cv2.COLOR_BGRA2RGB),
    "mono8": _Spec(1, 1, cv2.COLOR_GRAY2RGB),
    "8UC1": _Spec(1, 1, cv2.COLOR_GRAY2RGB),
    "rgb16": _Spec(3, 2, None),
    "bgr16": _Spec(3, 2, cv2.COLOR_BGR2RGB),
    "rgba16": _Spec(4, 2, cv2.COLOR_RGBA2RGB),
    "bgra16": _Spec(4, 2, cv2.COLOR_BGRA2RGB),
    "mono16": _Spec(1, 2, cv2.COLOR_GRAY2RGB),
    "16UC1": _Spec(1, 2, cv2.COLOR_GRAY2RGB),
    "bayer_rggb8": _Spec(1, 1, cv2.COLOR_BayerBG2RGB),
    "bayer_bggr8": _Spec(1, 1, cv2.COLOR_BayerRG2RGB),
    "bayer_gbrg8": _Spec(1, 1, cv2.COLOR_BayerGR2RGB),
    "bayer_grbg8": _Spec(1, 1, cv2.COLOR_BayerGB2RGB),
    "yuv422": _Spec(2, 1, cv2.COLOR_YUV2RGB_UYVY),  # UYVY byte order
    "uyvy": _Spec(2, 1, cv2.COLOR_YUV2RGB_UYVY),
    "yuv422_yuy2": _Spec(2, 1, cv2.COLOR_YUV2RGB_YUY2),  # YUYV byte order
    "yuyv": _Spec(2, 1, cv2.COLOR_YUV2RGB_YUY2),
}
SUPPORTED_ENCODINGS: tuple[str, ...] = tuple(_SPECS)
OUTPUT_ENCODINGS: tuple[str, ...] = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
_FROM_RGB = {"rgb8": None, "bgr8": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGB2RGBA, "bgra8": cv2.COLOR_RGB2BGRA,
             "mono8": cv2.COLOR_RGB2GRAY}


def _spec(encoding: str, message_type: str = _IMG) -> _Spec:
    spec = _SPECS.get(encoding)
    if spec is None:
        raise ImageFormatError(message_type, "encoding", encoding, f"unsupported; supported: {', '.join(_SPECS)}")
    return spec


def _native_shape(spec: _Spec, height: int, width: int) -> tuple[int, ...]:
    return (height, width) if spec.channels == 1 else (height, width, spec.channels)


def image_to_array(msg: Image) -> np.ndarray:
    """The pixels in the encoding's native layout: a view of ``msg.data`` unless a byte swap is needed.

    Shapes: (H, W) for mono and Bayer, (H, W, 2) for packed YUV 4:2:2, (H, W, C) for colour;
    uint8, or native-endian uint16 for 16-bit encodings.
    """
    spec = _spec(msg.encoding)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height == 0:
        raise ImageFormatError(_IMG, "height", height, "zero-size image")
    if width == 0:
        raise ImageFormatError(_IMG, "width", width, "zero-size image")
    if spec.channels == 2 and width % 2:
        raise ImageFormatError(_IMG, "width", width, f"{msg.encoding} packs pixel pairs, so width must be even")
    row_bytes = width * spec.channels * spec.depth
    if step < row_bytes:
        raise ImageFormatError(_IMG, "step", step, f"shorter than width * bytes per pixel = {row_bytes}")
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if buf.size < height * step:
        raise ImageFormatError(_IMG, "data", f"{buf.size} bytes", f"shorter than height * step = {height * step}")
    rows = buf[: height * step].reshape(height, step)[:, :row_bytes]
    if spec.depth == 2:
        wire = np.dtype(">u2" if msg.is_bigendian else "<u2")
        rows = rows.view(wire)
        if wire != np.dtype(np.uint16):
            rows = rows.astype(np.uint16)
    return rows.reshape(_native_shape(spec, height, width))


_AUTO_PERCENTILES = (1.0, 99.0)
_AUTO_SAMPLE_STEP = 4  # percentiles from every 4th row and column: 1/16 of a frame says as much about its range


def parse_scale_16bit(text: str) -> tuple[int, int] | None:
    """The fixed range of counts that ``text`` names: None for "auto", (0, 65535) for "full", (LO, HI) for "LO,HI".

    Raises ValueError naming what is accepted.
    """
    text = text.strip()
    if text == "auto":
        return None
    if text == "full":
        return (0, 65535)
    counts = re.fullmatch(r"(\d+)\s*,\s*(\d+)", text, re.ASCII)
    if counts is not None:
        low, high = int(counts[1]), int(counts[2])
        if low < high <= 65535:
            return (low, high)
    raise ValueError(f"16-bit scaling must be auto, full or LO,HI with 0 <= LO < HI <= 65535, got {text!r}")


def _to_8bit(native: np.ndarray, counts: tuple[int, int] | None) -> np.ndarray:
    """16-bit values onto 0-255 linearly between ``counts`` (clipped outside), or between the frame's own 1st and
    99th percentiles when None.

    Full range is the wrong default for the 16-bit cameras a night drone carries: a thermal core's raw counts span a
    few thousand of the 65536 (14-bit cores, radiometric units), and so do 12-bit sensors; scaled by 255/65535 such a
    frame has a few grey levels left (9 for 2040 counts), too few to track on. The per-frame stretch is what a
    thermal camera's own AGC does for its 8-bit output.
    """
    if counts is None:
        sample = native[::_AUTO_SAMPLE_STEP, ::_AUTO_SAMPLE_STEP].ravel()
        cumulative = np.cumsum(np.bincount(sample, minlength=65536))  # a histogram: 4x faster than np.percentile
        low, high = (int(v) for v in np.searchsorted(cumulative, [p / 100.0 * sample.size for p in _AUTO_PERCENTILES]))
        high = max(high, low + 1)
    else:
        low, high = counts
    # saturates at 0, so counts under LO go black; an array, since a scalar is ambiguous to OpenCV (an int
    # subtracts from the first channel only, a 4-tuple is read as a 4x1 array when the image is 1x1)
    shifted = cv2.subtract(native, np.full_like(native, low)) if low else native
    return cv2.convertScaleAbs(shifted, alpha=255.0 / (high - low))  # saturates at 255 above HI


def image_to_rgb(msg: Image, scale_16bit: tuple[int, int] | None = None) -> np.ndarray:
    """A frame (H, W, 3) uint8 RGB, C-contiguous. For contiguous rgb8 it shares memory with ``msg.data``.

    16-bit encodings map to 8 bits by ``scale_16bit`` (`parse_scale_16bit`; None = each frame's own range).
    """
    spec = _spec(msg.encoding)
    native = image_to_array(msg)
    if spec.depth == 2:
        native = _to_8bit(native, scale_16bit)
    if spec.to_rgb is None:
        return np.ascontiguousarray(native)
    return cv2.cvtColor(np.ascontiguousarray(native), spec.to_rgb)


def array_to_image(
    array: np.ndarray, encoding: str, header: Header | None = None, step: int | None = None, is_bigendian: bool = False
) -> Image:
    """An Image from a native-layout array (see ``image_to_array``), with optional row padding and byte order."""
    spec = _spec(encoding)
    array = np.asarray(array)
    dtype = np.uint8 if spec.depth == 1 else np.uint16
    if array.dtype != dtype:
        raise ImageFormatError(_IMG, "encoding", encoding, f"needs a {np.dtype(dtype).name} array, got {array.dtype}")
    if array.ndim < 2 or array.shape[0] == 0 or array.shape[1] == 0:
        raise ImageFormatError(_IMG, "height", array.shape, "zero-size or non-image array")
    height, width = int(array.shape[0]), int(array.shape[1])
    if array.shape != _native_shape(spec, height, width):
        raise ImageFormatError(_IMG, "encoding", encoding, f"array shape {array.shape} does not match")
    row_bytes = width * spec.channels * spec.depth
    step = row_bytes if step is None else int(step)
    if step < row_bytes:
        raise ImageFormatError(_IMG, "step", step, f"shorter than width * bytes per pixel = {row_bytes}")
    if spec.depth == 2:
        array = array.astype(">u2" if is_bigendian else "<u2", copy=False)
    flat = np.ascontiguousarray(array).reshape(height, row_bytes // spec.depth).view(np.uint8)
    if step > row_bytes:
        padded = np.zeros((height, step), dtype=np.uint8)
        padded[:, :row_bytes] = flat
        flat = padded
    msg = Image(height=height, width=width, encoding=encoding, is_bigendian=int(bool(is_bigendian)), step=step)
    if header is not None:
        msg.header = header
    msg.data.frombytes(memoryview(flat).cast("B"))
    return msg


def _check_frame(frame: np.ndarray) -> np.ndarray:
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        shape = getattr(frame, "shape", None)
        raise ImageFormatError(_IMG, "data", shape, "a frame must be an (H, W, 3) uint8 RGB array")
    return frame


def rgb_to_image(frame: np.ndarray, header: Header | None = None, encoding: str = "rgb8") -> Image:
    """An Image of an RGB frame, converted to ``encoding`` (one of OUTPUT_ENCODINGS)."""
    frame = _check_frame(frame)
    if encoding not in _FROM_RGB:
        raise ImageFormatError(_IMG, "encoding", encoding, f"cannot write; choose one of {', '.join(OUTPUT_ENCODINGS)}")
    code = _FROM_RGB[encoding]
    native = frame if code is None else cv2.cvtColor(frame, code)
    return array_to_image(native, encoding, header)


def _compressed_channel_order(fmt: str) -> str:
    """image_transport writes '<source enc>; <jpeg|png> compressed <bgr8|rgb8|...>'; OpenCV decodes to BGR."""
    tail = fmt.rsplit("compressed", 1)[-1].strip() if "compressed" in fmt else ""
    return "rgb" if tail.startswith("rgb") else "bgr"


_quiet_lock = threading.Lock()
_quiet_users = [0, 0]  # blocks inside _opencv_quiet, and the log level before the first of them


@contextmanager
def _opencv_quiet() -> Iterator[None]:
    """OpenCV's log level at FATAL for the block: its decoders print ERROR lines of their own to stderr, which a
    node's log monitor reads as the node's errors. The level is the process's, so the last block out restores it.
    """
    with _quiet_lock:
        if _quiet_users[0] == 0:
            _quiet_users[1] = cv2.utils.logging.getLogLevel()
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_FATAL)
        _quiet_users[0] += 1
    try:
        yield
    finally:
        with _quiet_lock:
            _quiet_users[0] -= 1
            if _quiet_users[0] == 0:
                cv2.utils.logging.setLogLevel(_quiet_users[1])


def _single_channel_to_rgb(fmt: str) -> int:
    """image_transport compresses a Bayer image as its mosaic ('bayer_rggb8; jpeg compressed '): demosaic it by
    the source encoding before the ';' (8 or 16 bit, the 16-bit one already mapped to 8); else it is grey.
    """
    source = fmt.split(";", 1)[0].strip() if ";" in fmt else ""
    if source.startswith("bayer_") and source.endswith("16"):
        source = source[:-2] + "8"
    spec = _SPECS.get(source) if source.startswith("bayer_") else None
    return spec.to_rgb if spec is not None and spec.to_rgb is not None else cv2.COLOR_GRAY2RGB


def compressed_to_rgb(msg: CompressedImage, scale_16bit: tuple[int, int] | None = None) -> np.ndarray:
    """A frame (H, W, 3) uint8 RGB from a JPEG or PNG CompressedImage (8 or 16 bit, grey, colour or alpha); 16-bit
    PNGs map to 8 bits as in `image_to_rgb`.
    """
    fmt = str(msg.format).strip().lower()
    if "compresseddepth" in fmt:
        raise ImageFormatError(_CIMG, "format", msg.format, "compressedDepth is not supported; send jpeg or png")
    if fmt and not any(kind in fmt for kind in ("jpeg", "jpg", "png")):
        raise ImageFormatError(_CIMG, "format", msg.format, "unsupported; supported: jpeg, png")
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size == 0:
        raise ImageFormatError(_CIMG, "data", "0 bytes", "empty")
    try:
        with _opencv_quiet():  # its own ERROR line on a broken PNG; the caller gets the reason below instead
            decoded = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error as err:  # e.g. a header declaring more pixels than OpenCV's safety limit
        reason = str(err).strip().splitlines()[-1]
        raise ImageFormatError(_CIMG, "data", f"{data.size} bytes", f"OpenCV refused to decode it: {reason}") from None
    if decoded is None or decoded.size == 0:
        raise ImageFormatError(_CIMG, "data", f"{data.size} bytes", f"not a decodable {fmt or 'jpeg/png'} image")
    if decoded.dtype == np.uint16:
        decoded = _to_8bit(decoded, scale_16bit)
    elif decoded.dtype != np.uint8:
        raise ImageFormatError(_CIMG, "data", str(decoded.dtype), "only 8 and 16 bit images are supported")
    if decoded.ndim == 2 or decoded.shape[2] == 1:
        return cv2.cvtColor(decoded, _single_channel_to_rgb(fmt))
    rgb_order = _compressed_channel_order(fmt) == "rgb"
    if decoded.shape[2] == 4:
        return cv2.cvtColor(decoded, cv2.COLOR_RGBA2RGB if rgb_order else cv2.COLOR_BGRA2RGB)
    return np.ascontiguousarray(decoded) if rgb_order else cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)


def rgb_to_compressed(frame: np.ndarray, header: Header | None = None, fmt: str = "jpeg",
                      quality: int = 90) -> CompressedImage:
    """A CompressedImage in image_transport's format string convention ('rgb8; jpeg compressed bgr8')."""
    frame = _check_frame(frame)
    kind = fmt.strip().lower()
    if kind in ("jpeg", "jpg"):
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        kind = "jpeg"
    elif kind == "png":
        ok, buf = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    else:
        raise ImageFormatError(_CIMG, "format", fmt, "cannot write; choose jpeg or png")
    if not ok:
        raise ImageFormatError(_CIMG, "data", frame.shape, f"OpenCV could not encode {kind}")
    msg = CompressedImage(format=f"rgb8; {kind} compressed bgr8")
    if header is not None:
        msg.header = header
    msg.data.frombytes(memoryview(buf).cast("B"))
    return msg


def frame_of(msg, scale_16bit: tuple[int, int] | None = None) -> np.ndarray:
    """The RGB frame of an Image or CompressedImage (or their msg_adapters.cdr views), whichever it is."""
    if hasattr(msg, "format"):
        return compressed_to_rgb(msg, scale_16bit)
    return image_to_rgb(msg, scale_16bit)
