"""Crop geometry: where a box lands in a crop, padding outside the frame, exact inverse mapping, clipping."""
import math

import numpy as np
import pytest

from mambatrack_ros.tracking.crops import box_to_crop, clip_box, crop_side, damp_size, map_box_back, sample_target


def _frame_with_square(h: int, w: int, box: tuple[int, int, int, int]) -> np.ndarray:
    frame = np.full((h, w, 3), 40, np.uint8)
    x, y, bw, bh = box
    frame[y:y + bh, x:x + bw] = (250, 10, 120)
    return frame


def _bright_extent(crop: np.ndarray) -> tuple[float, float, float, float]:
    """Bounding box (x, y, w, h) of the pixels at least half-way to the square's red level."""
    ys, xs = np.nonzero(crop[:, :, 0] > 145)
    return xs.min(), ys.min(), xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()


def test_box_lands_at_the_crop_centre_with_the_expected_scale():
    box = (301, 143, 40, 40)
    frame = _frame_with_square(480, 640, box)
    crop, resize_factor, pad_mask = sample_target(frame, box, area_factor=2.0, output_size=128)
    assert crop.shape == (128, 128, 3) and crop.dtype == np.uint8
    assert resize_factor == pytest.approx(128 / 80)
    assert not pad_mask.any()
    x, y, w, h = _bright_extent(crop)
    # 40 px at 1.6 px per px is 64 px, centred in the 128 px crop: [32, 96).
    assert (x, y, w, h) == (32, 32, 64, 64)
    assert tuple(crop[64, 64]) == (250, 10, 120)
    assert tuple(crop[2, 2]) == (40, 40, 40)


def test_non_square_box_uses_the_geometric_mean_side():
    assert crop_side((0, 0, 20, 80), 4.0) == pytest.approx(160.0)
    _, resize_factor, _ = sample_target(np.zeros((300, 300, 3), np.uint8), (100, 50, 20, 80), 4.0, 256)
    assert resize_factor == pytest.approx(256 / 160)


def test_padding_outside_the_frame_is_black_and_masked():
    frame = np.full((100, 200, 3), 200, np.uint8)
    crop, resize_factor, pad_mask = sample_target(frame, (0, 0, 20, 20), area_factor=4.0, output_size=80)
    assert resize_factor == 1.0
    # The crop spans [-30, 50) on both axes: 30 rows and 30 columns are outside the frame.
    assert pad_mask.sum() == 80 * 80 - 50 * 50
    assert pad_mask[:30].all() and pad_mask[:, :30].all() and not pad_mask[30:, 30:].any()
    assert (crop[pad_mask] == 0).all()
    assert (crop[~pad_mask] == 200).all()


def test_crop_far_larger_than_the_frame_stays_cheap_and_correct():
    frame = np.full((50, 60, 3), 90, np.uint8)
    crop, resize_factor, pad_mask = sample_target(frame, (0, 0, 60, 50), area_factor=40.0, output_size=64)
    assert crop.shape == (64, 64, 3)
    assert resize_factor == pytest.approx(64 / (math.sqrt(3000) * 40))
    assert 0 < (~pad_mask).sum() < 16  # the whole frame shrinks to a few pixels in the middle
    assert pad_mask[0, 0] and not pad_mask[32, 32]


def test_map_box_back_inverts_box_to_crop():
    source = (123.4, 56.7, 31.0, 17.5)
    resize_factor = 256 / crop_side(source, 4.0)
    for box in [(130.0, 60.0, 20.0, 12.0), (-15.5, 3.25, 80.0, 44.0), source]:
        in_crop = box_to_crop(box, source, resize_factor, 256)
        assert map_box_back(in_crop, source, resize_factor, 256) == pytest.approx(box, abs=1e-9)
    # The source box itself is centred in its own crop.
    x, y, w, h = box_to_crop(source, source, resize_factor, 256)
    assert (x + w / 2, y + h / 2) == pytest.approx((128.0, 128.0))


def test_box_to_crop_agrees_with_the_pixels_sample_target_produces():
    box = (200, 100, 30, 30)
    frame = _frame_with_square(360, 480, box)
    source = (190.0, 95.0, 30.0, 30.0)  # the crop is centred a little off the target
    crop, resize_factor, _ = sample_target(frame, source, 4.0, 240)
    expected = box_to_crop(box, source, resize_factor, 240)
    assert _bright_extent(crop) == pytest.approx(expected, abs=1.0)


def test_clip_box_keeps_a_usable_box_inside_the_frame():
    assert clip_box((10.0, 20.0, 30.0, 40.0), 100, 200) == (10.0, 20.0, 30.0, 40.0)
    assert clip_box((190.0, -5.0, 30.0, 30.0), 100, 200) == (190.0, 0.0, 10.0, 25.0)
    assert clip_box((500.0, 500.0, 30.0, 30.0), 100, 200) == (190.0, 90.0, 10.0, 10.0)
    assert clip_box((50.0, 50.0, 2.0, 1.0), 100, 200, min_size=10.0) == (50.0, 50.0, 10.0, 10.0)
    assert clip_box((0.0, 0.0, 50.0, 50.0), 6, 8, min_size=10.0) == (0.0, 0.0, 8.0, 6.0)


def test_damp_size_keeps_the_centre_and_applies_a_share_of_the_scale_change():
    previous, predicted = (100.0, 100.0, 20.0, 40.0), (90.0, 60.0, 80.0, 160.0)  # 4x larger, centre (130, 140)
    assert damp_size(predicted, previous, 1.0) == predicted
    x, y, w, h = damp_size(predicted, previous, 0.5)
    assert (w, h) == pytest.approx((40.0, 80.0))  # sqrt(4) = 2x: half the change in log scale
    assert (x + w / 2, y + h / 2) == pytest.approx((130.0, 140.0))
    shrunk = damp_size((100.0, 100.0, 5.0, 10.0), previous, 0.5)
    assert shrunk[2:] == pytest.approx((10.0, 20.0)), "a shrink is damped the same way as a growth"


@pytest.mark.parametrize("box", [(0, 0, 0, 10), (0, 0, 10, -1), (0, 0, float("nan"), 5), (1, 2, 3)])
def test_bad_box_is_rejected_with_its_value(box):
    with pytest.raises(ValueError, match="box"):
        sample_target(np.zeros((10, 10, 3), np.uint8), box, 2.0, 16)


def test_crop_at_scale_one_is_an_exact_copy_of_the_frame_region():
    frame = np.random.default_rng(3).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    crop, resize_factor, pad_mask = sample_target(frame, (50, 30, 20, 20), area_factor=2.0, output_size=40)
    assert resize_factor == 1.0 and not pad_mask.any()
    np.testing.assert_array_equal(crop, frame[20:60, 40:80])


def test_ground_truth_crop_of_a_real_frame(shared_data):
    import cv2

    sequence = shared_data / "tracking" / "otb_Crossing"
    if not sequence.is_dir():
        pytest.skip(f"{sequence} not found")
    frame = cv2.cvtColor(cv2.imread(str(sorted((sequence / "img").iterdir())[0])), cv2.COLOR_BGR2RGB)
    x, y, w, h = (float(v) for v in (sequence / "groundtruth_rect.txt").read_text().splitlines()[0].split(","))
    side = 2 * round(math.sqrt(w * h) / 2)  # even, so the square around a whole-pixel centre is whole pixels
    left, top = round(x + w / 2) - side // 2, round(y + h / 2) - side // 2
    square = (left, top, side, side)
    crop, _, pad_mask = sample_target(frame, square, 1.0, side)
    assert not pad_mask.any()
    np.testing.assert_array_equal(crop, frame[top:top + side, left:left + side])
    # Resized to 128, the crop is what OpenCV's resize of that region gives (same pixel-centre convention),
    # except in the outermost pixels, where resize replicates the region's edge and the crop sees the frame.
    crop, _, _ = sample_target(frame, square, 1.0, 128)
    reference = cv2.resize(frame[top:top + side, left:left + side], (128, 128), interpolation=cv2.INTER_LINEAR)
    inner = (slice(4, -4), slice(4, -4))
    assert np.abs(crop[inner].astype(int) - reference[inner].astype(int)).max() <= 1
