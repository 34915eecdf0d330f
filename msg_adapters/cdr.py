"""Zero-copy views of serialized (CDR) Image and CompressedImage messages.

rclpy's deserialisation copies the pixels twice (into a C struct, then into a Python array.array): 1.2 ms
for a 1280x720 rgb8 image and 6.9 ms for 1920x1080 on this project's 2-core machine, with the GIL held.
A node that drops most frames of a fast camera pays that for every frame it never looks at. Subscribing
with ``raw=True`` and reading the few fixed fields here costs microseconds; the pixels stay in the bytes.
The views carry the same attribute names as the messages, so every reader in msg_adapters accepts them.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from .image import ImageFormatError

_ENCAPSULATION = {b"\x00\x01": "<", b"\x00\x00": ">"}  # plain CDR, little / big endian (XCDR1)


@dataclass(frozen=True)
class ImageView:
    header: Header
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: memoryview


@dataclass(frozen=True)
class CompressedImageView:
    header: Header
    format: str
    data: memoryview


class _Reader:
    def __init__(self, raw: bytes, what: str) -> None:
        self.buf = memoryview(raw)
        self.what = what
        self.order = _ENCAPSULATION.get(bytes(self.buf[:2]))
        self.pos = 4  # alignment counts from the end of the 4-byte encapsulation header

    def _need(self, size: int, field: str) -> None:
        if self.pos + size > len(self.buf):
            raise ImageFormatError(self.what, field, f"{len(self.buf)} bytes", "serialized message is truncated")

    def u32(self, field: str, signed: bool = False) -> int:
        self.pos = 4 + ((self.pos - 4 + 3) & ~3)  # 4-byte values sit at 4-byte offsets
        self._need(4, field)
        (value,) = struct.unpack_from(self.order + ("i" if signed else "I"), self.buf, self.pos)
        self.pos += 4
        return value

    def u8(self, field: str) -> int:
        self._need(1, field)
        self.pos += 1
        return self.buf[self.pos - 1]

    def string(self, field: str) -> str:
        size = self.u32(field)
        self._need(size, field)
        text = bytes(self.buf[self.pos:self.pos + max(size - 1, 0)]).decode("utf-8", "replace")
        self.pos += size
        return text

    def octets(self, field: str) -> memoryview:
        size = self.u32(field)
        self._need(size, field)
        self.pos += size
        return self.buf[self.pos - size:self.pos]

    def header(self) -> Header:
        sec = self.u32("header.stamp.sec", signed=True)
        nanosec = self.u32("header.stamp.nanosec")
        frame_id = self.string("header.frame_id")
        if sec < 0:
            raise ImageFormatError(self.what, "header.stamp.sec", sec, "negative stamp")
        # As sent, not normalised: outputs carry the image's header, and a nanosec >= 1e9 is the sender's to mend.
        return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def image_from_cdr(raw: bytes) -> ImageView | Image:
    """A view of a serialized sensor_msgs/Image; other CDR variants are deserialised by rclpy instead."""
    reader = _Reader(raw, "sensor_msgs/Image")
    if reader.order is None:
        return deserialize_message(bytes(raw), Image)
    header = reader.header()
    height, width = reader.u32("height"), reader.u32("width")
    encoding = reader.string("encoding")
    is_bigendian = reader.u8("is_bigendian")
    step = reader.u32("step")
    return ImageView(header, height, width, encoding, is_bigendian, step, reader.octets("data"))


def compressed_from_cdr(raw: bytes) -> CompressedImageView | CompressedImage:
    """A view of a serialized sensor_msgs/CompressedImage (as ``image_from_cdr``)."""
    reader = _Reader(raw, "sensor_msgs/CompressedImage")
    if reader.order is None:
        return deserialize_message(bytes(raw), CompressedImage)
    header = reader.header()
    fmt = reader.string("format")
    return CompressedImageView(header, fmt, reader.octets("data"))
