"""OPE metrics on hand-computed cases."""
import numpy as np
import pytest

from mambatrack_ros.evaluation.metrics import (
    SUCCESS_THRESHOLDS,
    aggregate,
    center_error,
    iou,
    norm_center_error,
    norm_precision_curve,
    ope_scores,
    precision_curve,
    success_curve,
)

GT = np.array([[10.0, 20.0, 40.0, 20.0]] * 10)


def test_perfect_tracker_scores_one_except_the_strict_last_iou_bin() -> None:
    s = ope_scores(GT, GT)
    assert s.precision == 1.0 and s.norm_precision == 1.0 and s.norm_precision_at_020 == 1.0
    assert s.success_50 == 1.0
    # IoU > 1.0 is never true, so every toolkit gives a perfect tracker 20/21.
    assert s.auc == pytest.approx(20 / 21)
    np.testing.assert_array_equal(s.success, [1.0] * 20 + [0.0])


def test_iou_of_known_overlaps() -> None:
    a = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [0, 0, 10, 10], [0, 0, 10, 10]], float)
    b = np.array([[5, 0, 10, 10], [0, 0, 5, 10], [20, 20, 5, 5], [10, 0, 10, 10]], float)
    np.testing.assert_allclose(iou(a, b), [50 / 150, 0.5, 0.0, 0.0])


def test_constant_shift_gives_known_precision_and_success() -> None:
    pred = GT.copy()
    pred[:, 0] += 30.0  # 30 px right: over 20 px, half the 40 px width
    s = ope_scores(pred, GT)
    # Frame 0 is forced to the ground truth (toolkit rule), the other 9 all miss at 20 px.
    assert s.precision == pytest.approx(0.1)
    assert s.precision_curve[30] == pytest.approx(1.0) and s.precision_curve[29] == pytest.approx(0.1)
    # IoU of the shifted box = 10*20 / (2*800 - 200) = 1/7 ≈ 0.143: passes thresholds 0, 0.05, 0.1.
    np.testing.assert_allclose(iou(pred[1:], GT[1:]), 1 / 7)
    expected = np.where(SUCCESS_THRESHOLDS < 1 / 7, 1.0, 0.1)
    expected[-1] = 0.0  # frame 0 is exact, but IoU > 1.0 fails even for it
    np.testing.assert_allclose(s.success, expected)
    # Normalized centre error = 30 / 40 = 0.75 > 0.5: only the forced frame counts.
    assert s.norm_precision_at_020 == pytest.approx(0.1) and s.norm_precision == pytest.approx(0.1)


def test_normalized_precision_conventions_differ() -> None:
    pred = GT.copy()
    pred[:, 0] += 6.0  # normalized error 6/40 = 0.15 on frames 1..9
    s = ope_scores(pred, GT, force_first=False)
    assert norm_center_error(pred, GT)[0] == pytest.approx(0.15)
    assert s.norm_precision_at_020 == 1.0  # pysot: curve at 0.20
    assert s.norm_precision == pytest.approx(36 / 51)  # MMOT: mean over 51 bins, hits from 0.15 on
    assert center_error(pred, GT)[0] == pytest.approx(6.0)


def test_first_frame_rule_can_be_turned_off() -> None:
    pred = GT + np.array([100.0, 0, 0, 0])
    assert ope_scores(pred, GT).precision == pytest.approx(0.1)
    assert ope_scores(pred, GT, force_first=False).precision == 0.0


def test_invalid_ground_truth_rows_per_toolkit() -> None:
    gt = GT.copy()
    gt[3] = np.nan
    gt[4, 2] = 0.0
    pred = GT.copy()
    pred[1:, 0] += 1000.0  # every frame after the first misses
    excluded = ope_scores(pred, gt)
    assert excluded.num_frames == 8 and excluded.precision == pytest.approx(1 / 8)
    pysot = ope_scores(pred, gt, invalid_gt="pysot")
    # pysot: invalid frames stay in the denominator, fail success, pass precision.
    assert pysot.num_frames == 10
    assert pysot.precision == pytest.approx(3 / 10)
    assert pysot.success[0] == pytest.approx(1 / 10)


def test_non_finite_prediction_is_a_miss() -> None:
    pred = GT.copy()
    pred[2] = np.nan
    s = ope_scores(pred, GT)
    assert s.precision == pytest.approx(0.9) and s.success[0] == pytest.approx(0.9)


def test_curve_functions_match_ope_scores() -> None:
    rng = np.random.default_rng(0)
    pred = GT + rng.normal(0, 5, GT.shape)
    s = ope_scores(pred, GT)
    np.testing.assert_array_equal(success_curve(pred, GT), s.success)
    np.testing.assert_array_equal(precision_curve(pred, GT), s.precision_curve)
    np.testing.assert_array_equal(norm_precision_curve(pred, GT), s.norm_precision_curve)


def test_aggregate_averages_curves_and_mmot_attribute_quirk() -> None:
    perfect = ope_scores(GT, GT)
    missed = ope_scores(GT + [500.0, 0, 0, 0], GT, force_first=False)
    overall = aggregate([perfect, missed])
    assert overall.precision == pytest.approx(0.5) and overall.num_sequences == 2
    assert overall.auc == pytest.approx((20 / 21) / 2)
    assert aggregate([perfect], total=4).precision == pytest.approx(0.25)
    with pytest.raises(ValueError, match="at least one"):
        aggregate([])


def test_bad_shapes_are_named() -> None:
    with pytest.raises(ValueError, match="pred has 9 boxes but gt has 10"):
        ope_scores(GT[:9], GT)
    with pytest.raises(ValueError, match=r"gt: expected an \[N, 4\]"):
        ope_scores(GT, GT[:, :3])
    with pytest.raises(ValueError, match="invalid_gt"):
        ope_scores(GT, GT, invalid_gt="vot")  # type: ignore[arg-type]


def test_score_takes_frames_in_stamp_order_and_a_first_frame_without_a_box_is_a_miss() -> None:
    from mambatrack_ros.evaluation.metrics import score

    gt = {10: (0.0, 0.0, 10.0, 10.0), 20: (5.0, 5.0, 10.0, 10.0)}
    late_start = score({10: None, 20: gt[20]}, gt)  # the ROI came with the second frame
    assert late_start.auc == pytest.approx(score({20: gt[20], 10: None}, gt).auc), "insertion order is no order"
    assert late_start.success_50 == pytest.approx(0.5)
    assert score({10: None, 20: None}, gt).auc == 0.0, "a run that tracked nothing scores nothing"
