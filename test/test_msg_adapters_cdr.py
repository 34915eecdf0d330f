"""Zero-copy CDR views against rclpy's own serialisation (every alignment case of the variable strings)."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import CompressedImage, Image

from msg_adapters import ImageFormatError, array_to_image, frame_of, image_to_array, make_header, stamp_ns
from msg_adapters.cdr import CompressedImageView, ImageView, compressed_from_cdr, image_from_cdr


@pytest.mark.parametrize("frame_id", ["", "c", "ca", "cam", "camera_optical_frame"])
@pytest.mark.parametrize("encoding,shape,dtype,step_pad", [
    ("rgb8", (5, 7, 3), np.uint8, 0), ("mono16", (4, 6), np.uint16, 2), ("bayer_rggb8", (4, 6), np.uint8, 3),
    ("yuv422", (3, 4, 2), np.uint8, 1)])
def test_image_view_matches_rclpy_serialisation(frame_id, encoding, shape, dtype, step_pad):
    rng = np.random.default_rng(len(frame_id))
    native = rng.integers(0, np.iinfo(dtype).max, shape, dtype=dtype)
    row = shape[1] * (shape[2] if len(shape) == 3 else 1) * np.dtype(dtype).itemsize
    msg = array_to_image(native, encoding, make_header(1_700_000_000_123_456_789, frame_id), step=row + step_pad,
                         is_bigendian=encoding == "mono16")
    raw = serialize_message(msg)
    view = image_from_cdr(raw)
    assert isinstance(view, ImageView)
    assert (view.height, view.width, view.encoding, view.is_bigendian, view.step) == (
        msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step)
    assert (stamp_ns(view.header), view.header.frame_id) == (1_700_000_000_123_456_789, frame_id)
    np.testing.assert_array_equal(image_to_array(view), native)
    assert np.shares_memory(image_to_array(view), np.frombuffer(raw, np.uint8)) or encoding == "mono16"


def test_compressed_view_and_frame_of():
    import cv2

    rgb = np.random.default_rng(0).integers(0, 255, (6, 8, 3), dtype=np.uint8)
    _, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    msg = CompressedImage(header=make_header(42, "cam"), format="rgb8; png compressed bgr8", data=png.tobytes())
    view = compressed_from_cdr(serialize_message(msg))
    assert isinstance(view, CompressedImageView) and view.format == msg.format and stamp_ns(view.header) == 42
    np.testing.assert_array_equal(frame_of(view), rgb)
    image = image_from_cdr(serialize_message(array_to_image(rgb, "rgb8")))
    np.testing.assert_array_equal(frame_of(image), rgb)


def _big_endian_image_cdr(frame_id: str, encoding: str, height: int, width: int, step: int, data: bytes) -> bytes:
    """An independent CDR writer for the big-endian case (rclpy only writes little endian here)."""
    out = bytearray(b"\x00\x00\x00\x00")

    def align4():
        out.extend(b"\x00" * (-(len(out) - 4) % 4))

    def u32(v):
        align4()
        out.extend(struct.pack(">I", v))

    def string(s):
        u32(len(s) + 1)
        out.extend(s.encode() + b"\x00")

    u32(7), u32(8), string(frame_id), u32(height), u32(width), string(encoding)
    out.append(0)
    u32(step), u32(len(data))
    out.extend(data)
    return bytes(out)


def test_big_endian_cdr_is_read_too():
    raw = _big_endian_image_cdr("cam", "mono8", 2, 3, 3, bytes(range(6)))
    view = image_from_cdr(raw)
    assert (view.header.stamp.sec, view.header.stamp.nanosec, view.header.frame_id) == (7, 8, "cam")
    np.testing.assert_array_equal(image_to_array(view), np.arange(6, dtype=np.uint8).reshape(2, 3))


@pytest.mark.parametrize("keep,field", [(slice(0, 10), "header.stamp.nanosec"), (slice(0, -3), "data")])
def test_truncated_cdr_names_the_field(keep, field):
    raw = serialize_message(Image(header=make_header(1, "cam"), height=4, width=4, encoding="mono8", step=4,
                                  data=bytes(16)))
    with pytest.raises(ImageFormatError) as err:
        image_from_cdr(raw[keep])
    assert err.value.field == field


@pytest.mark.parametrize("sec,nanosec", [(100, 1_500_000_000), (2**31 - 1, 2**32 - 1)])
def test_a_view_keeps_the_stamp_as_sent(sec, nanosec):
    """Outputs carry the image's header, so a downstream match on it needs the fields unchanged, even where
    the sender broke the nanosec < 1e9 convention (the sum is out of range for a normalised stamp here)."""
    msg = array_to_image(np.zeros((2, 2, 3), np.uint8), "rgb8")
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    view = image_from_cdr(serialize_message(msg))
    assert (view.header.stamp.sec, view.header.stamp.nanosec) == (sec, nanosec)
