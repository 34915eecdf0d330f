"""msg_adapters against OpenCV's own conversions on a real frame (or a textured stand-in without shared data)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from builtin_interfaces.msg import Time
from sensor_msgs.msg import CompressedImage, Image, RegionOfInterest

from msg_adapters import (
    ImageFormatError,
    MessageFieldError,
    array_to_image,
    box_to_roi,
    compressed_to_rgb,
    frame_of,
    image_to_array,
    image_to_rgb,
    make_header,
    parse_scale_16bit,
    rgb_to_compressed,
    rgb_to_image,
    roi_to_box,
    stamp_ns,
)
from msg_adapters.diagnostics import make_diagnostics, read_diagnostics

H, W = 120, 160


@pytest.fixture(scope="module")
def rgb() -> np.ndarray:
    """A real photo when the shared data is here, else smooth texture; both exercise every channel."""
    from conftest import SHARED_DATA

    path = SHARED_DATA / "tracking" / "otb_Crossing" / "img" / "0001.jpg"
    if path.is_file():
        frame = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        return np.ascontiguousarray(cv2.resize(frame, (W, H), interpolation=cv2.INTER_AREA))
    yy, xx = np.mgrid[0:H, 0:W]
    return np.stack([xx * 255 // W, yy * 255 // H, (xx + yy) * 255 // (H + W)], -1).astype(np.uint8)


def _raw_image(native: np.ndarray, encoding: str, pad: int = 0, big: bool = False) -> Image:
    """An Image built from bytes by hand, independent of array_to_image, with `pad` bytes per row."""
    wire = native.astype(">u2" if big else "<u2") if native.dtype == np.uint16 else native
    rows = np.ascontiguousarray(wire).reshape(native.shape[0], -1).view(np.uint8)
    rows = np.hstack([rows, np.full((rows.shape[0], pad), 7, np.uint8)])
    return Image(height=native.shape[0], width=native.shape[1], encoding=encoding, is_bigendian=int(big),
                 step=rows.shape[1], data=rows.tobytes())


@pytest.mark.parametrize("encoding,to_native,back", [
    ("rgb8", None, None),
    ("bgr8", cv2.COLOR_RGB2BGR, cv2.COLOR_BGR2RGB),
    ("rgba8", cv2.COLOR_RGB2RGBA, cv2.COLOR_RGBA2RGB),
    ("bgra8", cv2.COLOR_RGB2BGRA, cv2.COLOR_BGRA2RGB),
    ("mono8", cv2.COLOR_RGB2GRAY, cv2.COLOR_GRAY2RGB),
])
@pytest.mark.parametrize("pad", [0, 5])
def test_8bit_encodings_match_opencv(rgb, encoding, to_native, back, pad):
    native = rgb if to_native is None else cv2.cvtColor(rgb, to_native)
    msg = _raw_image(native, encoding, pad)
    np.testing.assert_array_equal(image_to_array(msg), native)
    out = image_to_rgb(msg)
    assert out.shape == (H, W, 3) and out.dtype == np.uint8 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, rgb if back is None else cv2.cvtColor(native, back))
    if encoding != "mono8":
        np.testing.assert_array_equal(out, rgb)  # lossless layouts give the frame back exactly


def test_rgb8_without_padding_is_a_zero_copy_view(rgb):
    msg = rgb_to_image(rgb)
    out = image_to_rgb(msg)
    assert np.shares_memory(out, np.frombuffer(msg.data, np.uint8))
    padded = _raw_image(rgb, "rgb8", pad=3)
    assert np.shares_memory(image_to_array(padded), np.frombuffer(padded.data, np.uint8))


@pytest.mark.parametrize("encoding", ["mono16", "16UC1"])
@pytest.mark.parametrize("big", [False, True])
def test_16bit_mono_honours_byte_order_and_padding(rgb, encoding, big):
    gray16 = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.uint16) * 257 + 3
    msg = _raw_image(gray16, encoding, pad=4, big=big)
    np.testing.assert_array_equal(image_to_array(msg), gray16)
    expected = cv2.cvtColor(cv2.convertScaleAbs(gray16, alpha=255 / 65535), cv2.COLOR_GRAY2RGB)
    np.testing.assert_array_equal(image_to_rgb(msg, parse_scale_16bit("full")), expected)
    # array_to_image writes the same bytes the hand-built message has
    written = array_to_image(gray16, encoding, step=msg.step, is_bigendian=big)
    np.testing.assert_array_equal(image_to_array(written), gray16)
    assert written.is_bigendian == int(big)


def _thermal(rgb: np.ndarray) -> np.ndarray:
    """Counts as a thermal core gives them: a band of 2040 of the 65536 (7000-9040), here the photo's grey levels."""
    return 7000 + cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.uint16) * 8


def test_auto_16bit_scaling_stretches_each_frame_and_full_range_leaves_a_thermal_band_a_few_grey_levels(rgb):
    counts = _thermal(rgb)
    msg = _raw_image(counts, "mono16", pad=2)
    full = image_to_rgb(msg, parse_scale_16bit("full"))[..., 0]
    assert len(np.unique(full)) <= 9  # 2040 counts * 255 / 65535: what a tracker would be given
    auto = image_to_rgb(msg)[..., 0]  # auto is the default
    low, high = np.percentile(counts, (1, 99))
    assert (auto[counts <= low] <= 3).all() and (auto[counts >= high] >= 252).all()
    assert len(np.unique(auto)) > 4 * len(np.unique(full))
    order = np.argsort(counts, axis=None, kind="stable")
    assert (np.diff(auto.ravel()[order].astype(int)) >= 0).all(), "the stretch keeps the order of the counts"
    brighter = _raw_image(counts + 3000, "mono16")  # the same scene warmer: AGC gives the same picture
    assert np.abs(image_to_rgb(brighter).astype(int) - image_to_rgb(msg).astype(int)).max() <= 1


@pytest.mark.parametrize("encoding", ["mono16", "rgb16", "bgra16"])
def test_a_fixed_16bit_range_clips_outside_it_in_every_channel(rgb, encoding):
    counts = _thermal(rgb)
    channels = {"mono16": 1, "rgb16": 3, "bgra16": 4}[encoding]
    native = counts if channels == 1 else np.repeat(counts[..., None], channels, axis=2)
    out = image_to_rgb(_raw_image(native, encoding), parse_scale_16bit("7500,8500"))
    expected = np.clip(np.round((counts.astype(float) - 7500) * 255 / 1000), 0, 255)
    for channel in range(3):
        np.testing.assert_allclose(out[..., channel], expected, atol=1)
    assert (out[counts <= 7500] == 0).all() and (out[counts >= 8500] == 255).all()


@pytest.mark.parametrize("shape", [(1, 1), (1, 4), (4, 1), (2, 2)])
def test_tiny_16bit_images_keep_their_shape(shape):
    counts = np.full(shape, 8000, np.uint16)
    for scale in ("auto", "full", "7000,9000"):
        assert image_to_rgb(_raw_image(counts, "mono16"), parse_scale_16bit(scale)).shape == (*shape, 3)


def test_a_16bit_png_is_scaled_as_a_raw_16bit_image(rgb):
    counts = _thermal(rgb)
    _, buf = cv2.imencode(".png", counts)
    png = CompressedImage(format="16UC1; png compressed mono16", data=buf.tobytes())
    raw = _raw_image(counts, "16UC1")
    for scale in ("auto", "full", "7000,8000"):
        np.testing.assert_array_equal(compressed_to_rgb(png, parse_scale_16bit(scale)),
                                      image_to_rgb(raw, parse_scale_16bit(scale)))


@pytest.mark.parametrize("text,counts", [("auto", None), ("full", (0, 65535)), ("7000,9000", (7000, 9000)),
                                         (" 100 , 200 ", (100, 200)), ("0,65535", (0, 65535))])
def test_16bit_scaling_is_parsed(text, counts):
    assert parse_scale_16bit(text) == counts


@pytest.mark.parametrize("text", ["", "Auto", "9000,7000", "5,5", "1,70000", "-1,100", "a,b", "1,2,3", "7000"])
def test_a_bad_16bit_scaling_is_refused_with_what_is_accepted(text):
    with pytest.raises(ValueError, match=r"auto, full or LO,HI with 0 <= LO < HI <= 65535"):
        parse_scale_16bit(text)


def _mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """Sample one channel per pixel; ROS names the 2x2 block that starts at the top-left pixel."""
    index = {"r": 0, "g": 1, "b": 2}
    out = np.empty(rgb.shape[:2], np.uint8)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, index[pattern[k]]]
    return out


@pytest.mark.parametrize("pattern,code", [("rggb", cv2.COLOR_BayerBG2RGB), ("bggr", cv2.COLOR_BayerRG2RGB),
                                          ("gbrg", cv2.COLOR_BayerGR2RGB), ("grbg", cv2.COLOR_BayerGB2RGB)])
def test_bayer_patterns_demosaic_to_the_scene(rgb, pattern, code):
    raw = _mosaic(rgb, pattern)
    out = image_to_rgb(_raw_image(raw, f"bayer_{pattern}8", pad=2))
    np.testing.assert_array_equal(out, cv2.cvtColor(raw, code))
    err = np.abs(out.astype(int) - rgb.astype(int)).mean()
    swapped = np.abs(out[..., ::-1].astype(int) - rgb.astype(int)).mean()
    assert err < 12 and err < swapped  # right pattern: close to the scene, closer than with R and B swapped


@pytest.mark.parametrize("pattern,code", [("rggb", cv2.COLOR_BayerBG2RGB), ("gbrg", cv2.COLOR_BayerGR2RGB)])
def test_compressed_bayer_is_demosaiced_by_its_source_encoding(rgb, pattern, code):
    """image_transport's compressed plugin keeps a Bayer image's mosaic and names it before the ';'."""
    raw = _mosaic(rgb, pattern)
    _, buf = cv2.imencode(".png", raw)
    for source in (f"bayer_{pattern}8", f"bayer_{pattern}16"):  # a 16-bit mosaic comes out as 8 bits, then this
        out = compressed_to_rgb(CompressedImage(format=f"{source}; png compressed ", data=buf.tobytes()))
        np.testing.assert_array_equal(out, cv2.cvtColor(raw, code))
    grey = compressed_to_rgb(CompressedImage(format="mono8; png compressed ", data=buf.tobytes()))
    np.testing.assert_array_equal(grey, cv2.cvtColor(raw, cv2.COLOR_GRAY2RGB))


@pytest.mark.parametrize("encoding,to_yuv,back", [
    ("yuv422", cv2.COLOR_RGB2YUV_UYVY, cv2.COLOR_YUV2RGB_UYVY),
    ("uyvy", cv2.COLOR_RGB2YUV_UYVY, cv2.COLOR_YUV2RGB_UYVY),
    ("yuv422_yuy2", cv2.COLOR_RGB2YUV_YUY2, cv2.COLOR_YUV2RGB_YUY2),
    ("yuyv", cv2.COLOR_RGB2YUV_YUY2, cv2.COLOR_YUV2RGB_YUY2),
])
def test_packed_yuv422(rgb, encoding, to_yuv, back):
    yuv = cv2.cvtColor(rgb, to_yuv)
    out = image_to_rgb(_raw_image(yuv, encoding, pad=6))
    np.testing.assert_array_equal(out, cv2.cvtColor(yuv, back))
    assert np.abs(out.astype(int) - rgb.astype(int)).mean() < 10


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
def test_rgb_to_image_round_trip(rgb, encoding):
    header = make_header(1_700_000_000_123_456_789, "cam")
    msg = rgb_to_image(rgb, header, encoding)
    assert (msg.encoding, msg.height, msg.width, msg.header.frame_id) == (encoding, H, W, "cam")
    assert msg.step == W * (4 if "a" in encoding[3:] else 3)
    np.testing.assert_array_equal(image_to_rgb(msg), rgb)


@pytest.mark.parametrize("mutate,field,value", [
    (dict(encoding="32FC1"), "encoding", "32FC1"),
    (dict(encoding="nv12"), "encoding", "nv12"),
    (dict(height=0), "height", "0"),
    (dict(width=0), "width", "0"),
    (dict(step=W * 3 - 1), "step", str(W * 3 - 1)),
    (dict(data=b"\x00" * (H * W * 3 - 1)), "data", str(H * W * 3 - 1)),
])
def test_bad_images_name_field_and_value(rgb, mutate, field, value):
    fields = dict(height=H, width=W, encoding="rgb8", step=W * 3, data=rgb.tobytes())
    fields.update(mutate)
    with pytest.raises(ImageFormatError) as err:
        image_to_rgb(Image(**fields))
    assert err.value.field == field and f"sensor_msgs/Image.{field}" in str(err.value) and value in str(err.value)


def test_odd_width_yuv_and_wrong_arrays_are_refused(rgb):
    with pytest.raises(ImageFormatError, match="width"):
        image_to_rgb(Image(height=2, width=3, encoding="yuv422", step=6, data=bytes(12)))
    with pytest.raises(ImageFormatError, match="uint16"):
        array_to_image(np.zeros((4, 4), np.uint8), "mono16")
    with pytest.raises(ImageFormatError, match="shape"):
        array_to_image(rgb, "mono8")
    with pytest.raises(ImageFormatError, match="H, W, 3"):
        rgb_to_image(rgb[..., 0])
    with pytest.raises(ImageFormatError, match="encoding"):
        rgb_to_image(rgb, encoding="yuv422")


def test_compressed_png_is_lossless_and_jpeg_close(rgb):
    header = make_header(42, "cam")
    png = rgb_to_compressed(rgb, header, "png")
    assert png.format == "rgb8; png compressed bgr8" and stamp_ns(png.header) == 42
    np.testing.assert_array_equal(compressed_to_rgb(png), rgb)
    jpeg = rgb_to_compressed(rgb, header, "jpeg", quality=95)
    assert np.abs(frame_of(jpeg).astype(int) - rgb.astype(int)).mean() < 4
    np.testing.assert_array_equal(frame_of(jpeg), cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg.data, np.uint8),
                                                                            cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))


def test_compressed_grey_16bit_and_rgb_order(rgb):
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    _, buf = cv2.imencode(".png", gray.astype(np.uint16) * 257)
    out = compressed_to_rgb(CompressedImage(format="16UC1; png compressed mono16", data=buf.tobytes()),
                            parse_scale_16bit("full"))
    np.testing.assert_array_equal(out, cv2.cvtColor(gray, cv2.COLOR_GRAY2RGB))
    _, buf = cv2.imencode(".png", rgb)  # an RGB-ordered encoder, declared as such
    np.testing.assert_array_equal(compressed_to_rgb(CompressedImage(format="png compressed rgb8",
                                                                    data=buf.tobytes())), rgb)


@pytest.mark.parametrize("fmt,data,field", [
    ("tiff", b"\x01\x02", "format"),
    ("16UC1; compressedDepth png", b"\x01\x02", "format"),
    ("jpeg", b"", "data"),
    ("jpeg", b"not a jpeg at all", "data"),
])
def test_bad_compressed_images(fmt, data, field):
    with pytest.raises(ImageFormatError) as err:
        compressed_to_rgb(CompressedImage(format=fmt, data=data))
    assert err.value.field == field


def test_compressed_image_claiming_too_many_pixels_is_a_format_error():
    import struct
    import zlib

    png = bytearray(cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes())
    png[16:24] = struct.pack(">II", 200_000, 200_000)  # IHDR width, height
    png[29:33] = struct.pack(">I", zlib.crc32(bytes(png[12:29])) & 0xFFFFFFFF)
    with pytest.raises(ImageFormatError, match="OpenCV refused") as err:
        compressed_to_rgb(CompressedImage(format="png", data=bytes(png)))
    assert err.value.field == "data"


def test_a_broken_png_is_a_format_error_without_opencvs_own_error_line(capfd):
    """A node's log monitor reads OpenCV's '[ERROR:0@...] readHeader IHDR chunk ...' on stderr as the node's error."""
    level = cv2.utils.logging.getLogLevel()
    broken = b"\x89PNG\r\n\x1a\n" + b"junk" * 16
    with pytest.raises(ImageFormatError, match="not a decodable png image"):
        compressed_to_rgb(CompressedImage(format="png", data=broken))
    assert "ERROR" not in capfd.readouterr().err
    assert cv2.utils.logging.getLogLevel() == level, "the process's OpenCV log level is put back"


def test_roi_round_trip_and_refusals():
    assert roi_to_box(RegionOfInterest(x_offset=3, y_offset=4, width=20, height=10)) == (3.0, 4.0, 20.0, 10.0)
    roi = box_to_roi((2.6, 3.4, 10.2, 5.0))
    assert (roi.x_offset, roi.y_offset, roi.width, roi.height) == (3, 3, 10, 5)
    with pytest.raises(MessageFieldError, match="width"):
        roi_to_box(RegionOfInterest(width=0, height=5))
    with pytest.raises(MessageFieldError, match="x_offset"):
        box_to_roi((-4.0, 0.0, 1.0, 1.0))


def test_header_stamps_are_nanoseconds():
    header = make_header(1_700_000_000_999_999_999, "base")
    assert (header.stamp.sec, header.stamp.nanosec) == (1_700_000_000, 999_999_999)
    assert stamp_ns(header) == stamp_ns(header.stamp) == 1_700_000_000_999_999_999
    with pytest.raises(MessageFieldError, match="sec"):
        make_header(-1)


def test_diagnostics_round_trip():
    msg = make_diagnostics(Time(sec=5), "mambatrack: tracker", "cpu", "warn", "lost",
                           {"dropped": 3, "enhancer": True, "latency_ms": 12.3456789})
    (status,) = read_diagnostics(msg)
    assert stamp_ns(msg.header) == 5_000_000_000
    assert (status.level, status.message, status.hardware_id) == ("warn", "lost", "cpu")
    assert status.values == {"dropped": "3", "enhancer": "true", "latency_ms": "12.3457"}
    with pytest.raises(MessageFieldError, match="level"):
        make_diagnostics(0, "n", "h", "fatal", "", {})


def test_detections_carry_the_image_header_and_round_trip():
    detections = pytest.importorskip("msg_adapters.detections")
    header = make_header(1_234_567_890_123, "camera_optical")
    msg = detections.make_detections(header, (10.0, 20.0, 30.0, 40.0), 0.75, "red car", "3")
    assert stamp_ns(msg.header) == 1_234_567_890_123 and msg.header.frame_id == "camera_optical"
    (det,) = msg.detections
    assert stamp_ns(det.header) == stamp_ns(msg.header) and det.header is not msg.header
    assert (det.bbox.center.position.x, det.bbox.center.position.y, det.bbox.size_x, det.bbox.size_y) == (
        25.0, 40.0, 30.0, 40.0)
    assert (det.results[0].hypothesis.class_id, det.results[0].hypothesis.score, det.id) == ("red car", 0.75, "3")
    assert detections.detections_to_tracks(msg) == [
        detections.TrackedBox((10.0, 20.0, 30.0, 40.0), 0.75, "red car", "3")]
    empty = detections.make_detections(header, None)
    assert empty.detections == [] and stamp_ns(empty.header) == 1_234_567_890_123
    with pytest.raises(MessageFieldError, match="score"):
        detections.make_detection(header, (0, 0, 1, 1), float("nan"), "", "")
    with pytest.raises(MessageFieldError, match="size_x"):
        detections.make_detection(header, (0, 0, -1, 1), 0.5, "", "")
