"""TrackingPipeline in-process: the per-frame work the node and the bag replay share (random-weight model)."""
from __future__ import annotations

import numpy as np
import pytest
from ros_helpers import moving_square, random_checkpoint
from sensor_msgs.msg import Image

from mambatrack_ros.node.mailbox import Mailbox
from mambatrack_ros.pipeline import InputError, TrackingPipeline, check_box, check_prompt, fit_box
from mambatrack_ros.tracking.tracker import TrackerConfig, TrackState
from msg_adapters import ImageFormatError, image_to_rgb, make_header, rgb_to_compressed, rgb_to_image, stamp_ns
from msg_adapters.detections import detections_to_tracks

H, W = 240, 320


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    return random_checkpoint(tmp_path_factory.mktemp("ckpt"))


scene = moving_square


def test_prompt_and_box_checks():
    assert check_prompt("  red   car ") == "red car"
    for bad in ("", "   ", "x" * 100_001, "a\x00b"):
        with pytest.raises(InputError, match="prompt"):
            check_prompt(bad)
    with pytest.raises(InputError, match="width and height"):
        check_box((1, 2, 0, 5))
    with pytest.raises(InputError, match="non-finite"):
        check_box((float("nan"), 0, 1, 1))
    assert fit_box((-10, -10, 30, 30), W, H) == (0.0, 0.0, 20.0, 20.0)
    assert fit_box((W + 5, 0, 10, 10), W, H) is None


def test_mailbox_newest_frame_wins_and_reset_cancels_older_roi():
    box = Mailbox()
    assert box.post_frame(1) is False and box.post_frame(2) is True and box.dropped == 1
    box.post_roi((0, 0, 1, 1))
    box.post_reset()
    box.post_prompt("car")
    assert box.post_frame(3) is False, "after the reset the ROI's start frame is an ordinary frame"
    assert box.post_frame(4) is True
    work = box.take(timeout=0.1)
    assert (work.frame, work.reset, work.roi, work.prompt) == (4, True, None, "car")
    assert box.dropped == 3  # 1 by 2, 2 by the ROI (it predates it), 3 by 4
    box.post_reset()
    box.post_roi((1, 1, 2, 2))
    work = box.take(timeout=0.1)
    assert work.reset and work.roi == (1, 1, 2, 2)
    assert box.take(timeout=0.05) is None  # nothing pending: waits, then gives up
    box.close()
    assert box.take() is None


def test_mailbox_keeps_the_first_frame_after_a_roi_for_the_start():
    box = Mailbox()
    box.post_frame("before")
    box.post_roi((5, 5, 10, 10))
    for frame in ("start", "later", "newest"):
        box.post_frame(frame)
    first = box.take(timeout=0.1)
    assert (first.roi, first.frame) == ((5, 5, 10, 10), "start"), "the ROI must start on the frame after it"
    second = box.take(timeout=0.1)
    assert (second.roi, second.frame) == (None, "newest")
    assert box.dropped == 2  # "before" (predates the ROI) and "later" (newest wins behind the start frame)

    box.post_roi((1, 1, 4, 4))  # the worker takes the ROI before its frame arrives
    assert box.take(timeout=0.1).frame is None
    box.post_frame("start2")
    box.post_frame("after2")
    assert box.take(timeout=0.1).frame == "start2"
    assert box.take(timeout=0.1).frame == "after2"


def test_pipeline_copies_headers_and_restarts_with_new_track_ids(checkpoint):
    pipe = TrackingPipeline(TrackerConfig(checkpoint=checkpoint, device="cpu", enhance_mode="always"),
                            prompt="yellow box")
    idle = pipe.process(rgb_to_image(scene(0), make_header(1_000, "cam")))
    assert idle.result is None and idle.detections.detections == [] and stamp_ns(idle.detections.header) == 1_000

    pipe.on_roi((60.0, 100.0, 40.0, 40.0))
    first = pipe.process(rgb_to_image(scene(1), make_header(2_000, "cam")), want_enhanced=True, want_debug=True)
    assert first.started and first.track_id == "1" and first.result.state is TrackState.TRACKING
    (track,) = detections_to_tracks(first.detections)
    assert track.class_id == "yellow box" and track.track_id == "1" and track.box == first.result.box

    msg = rgb_to_compressed(scene(2), make_header(3_000, "cam"), "png")
    out = pipe.process(msg, want_enhanced=True, want_debug=True)
    for header in (out.detections.header, out.enhanced.header, out.debug.header):
        assert (stamp_ns(header), header.frame_id) == (3_000, "cam")
    assert (out.debug.height, out.debug.width) == (H, W) and out.enhanced.height == 256
    assert not np.array_equal(image_to_rgb(out.debug), scene(2))  # something was drawn
    assert out.result.enhanced

    pipe.on_roi((W + 50.0, 0.0, 10.0, 10.0))  # outside: warned and ignored, the track goes on
    kept = pipe.process(rgb_to_image(scene(3), make_header(4_000, "cam")))
    assert not kept.started and kept.track_id == "1" and kept.result is not None

    pipe.reset()
    assert pipe.process(rgb_to_image(scene(4), make_header(5_000, "cam"))).result is None
    pipe.on_roi((70.0, 100.0, 40.0, 40.0))
    assert pipe.process(rgb_to_image(scene(5), make_header(6_000, "cam"))).track_id == "2"

    with pytest.raises(ImageFormatError, match="encoding"):
        pipe.process(Image(height=2, width=2, encoding="32FC1", step=16, data=bytes(32)))


def test_warm_up_leaves_the_pipeline_idle_with_its_prompt_and_roi(tmp_path):
    config = TrackerConfig(checkpoint=random_checkpoint(tmp_path), device="cpu")
    pipeline = TrackingPipeline(config, initial_box=(60.0, 100.0, 40.0, 40.0), prompt="yellow box")
    pipeline.warm_up()
    assert pipeline.state is TrackState.IDLE and pipeline.prompt == "yellow box" and pipeline.track_id == ""
    out = pipeline.process(rgb_to_image(moving_square(0), make_header(1, "camera")))
    assert out.started and out.track_id == "1" and out.result.box == (60.0, 100.0, 40.0, 40.0)


def test_debug_image_shows_the_windows_searched_while_redetecting(checkpoint):
    from mambatrack_ros.pipeline.overlay import _WINDOW_COLOUR

    config = TrackerConfig(checkpoint=checkpoint, device="cpu", enhance_mode="never", score_threshold=1.0,
                           lost_frames=1, redetect_windows=2, redetect_threshold=1.0,  # every frame a miss
                           redetect_crops=0)  # three windows: where their top edges overlap, LINE_AA reaches the colour
    pipeline = TrackingPipeline(config, initial_box=(60.0, 100.0, 40.0, 40.0))
    outputs = [pipeline.process(rgb_to_image(scene(i), make_header(i, "camera")), want_debug=True) for i in range(4)]
    last = outputs[-1]
    assert last.result.state is TrackState.REDETECTING and not last.detections.detections
    assert len(last.result.searched) == 3, "the lost search and two windows"
    drawn = (image_to_rgb(last.debug) == _WINDOW_COLOUR).all(axis=2)
    outlines = np.zeros_like(drawn)
    for x, y, side, _ in last.result.searched:
        x0, y0, x1, y1 = round(x), round(y), round(x + side), round(y + side)
        for row in (y0, y1):
            outlines[max(row - 1, 0):max(row + 2, 0), max(x0, 0):max(x1 + 1, 0)] = True
        for col in (x0, x1):
            outlines[max(y0, 0):max(y1 + 1, 0), max(col - 1, 0):max(col + 2, 0)] = True
    assert drawn.sum() > 50 and not (drawn & ~outlines).any(), "the window outlines, and only there"
    plain = image_to_rgb(outputs[0].debug)
    assert not (plain == _WINDOW_COLOUR).all(axis=2).any(), "no windows while tracking"


def test_an_image_size_change_ends_the_track_with_a_warning(checkpoint, caplog):
    """The box is in the old image's pixels: going on would report boxes in the wrong place as tracked."""
    pipe = TrackingPipeline(TrackerConfig(checkpoint=checkpoint, device="cpu", enhance_mode="never"))
    pipe.on_roi((60.0, 100.0, 40.0, 40.0))
    assert pipe.process(rgb_to_image(scene(0), make_header(1, "cam"))).started
    half = np.ascontiguousarray(scene(1)[::2, ::2])
    with caplog.at_level("WARNING"):
        out = pipe.process(rgb_to_image(half, make_header(2, "cam")))
    assert out.result is None and out.detections.detections == [] and pipe.state is TrackState.IDLE
    assert "image size changed from 320x240 to 160x120 during track 1: the track ends" in caplog.text
    pipe.on_roi((30.0, 50.0, 20.0, 20.0))  # a new ROI starts a new track on the new size
    out = pipe.process(rgb_to_image(half, make_header(3, "cam")))
    assert out.started and out.track_id == "2"
    assert pipe.process(rgb_to_image(half, make_header(4, "cam"))).result is not None


def test_a_roi_outside_the_image_repeated_at_the_camera_rate_warns_once_a_while(checkpoint, caplog):
    pipe = TrackingPipeline(TrackerConfig(checkpoint=checkpoint, device="cpu", enhance_mode="never"))
    with caplog.at_level("WARNING"):
        for i in range(30):
            pipe.on_roi((1000.0, 1000.0, 40.0, 40.0))
            assert not pipe.process(rgb_to_image(scene(i), make_header(i + 1, "cam"))).started
        pipe.on_roi((2000.0, 10.0, 40.0, 40.0))  # another bad ROI gets its own first warning
        pipe.process(rgb_to_image(scene(0), make_header(99, "cam")))
    outside = [r.getMessage() for r in caplog.records if "lies outside the 320x240 image" in r.getMessage()]
    assert [m.split(" lies")[0] for m in outside] == ["ROI (1000.0, 1000.0, 40.0, 40.0)",
                                                      "ROI (2000.0, 10.0, 40.0, 40.0)"]
