"""Decisions with known inputs: the lost/recover rule, peak decoding with the window, enhancer gating."""
import numpy as np
import pytest
import torch

from mambatrack_ros.tracking.crops import sample_target
from mambatrack_ros.tracking.gating import EnhanceMode, crop_brightness, should_enhance
from mambatrack_ros.tracking.response import decode_response, hann2d
from mambatrack_ros.tracking.state import LostMonitor, TrackState
from mambatrack_ros.tracking.tracker import TrackerConfig


def test_lost_after_n_low_scores_and_recovered_by_one_good_score():
    monitor = LostMonitor(score_threshold=0.5, lost_frames=3)
    assert monitor.state is TrackState.IDLE
    with pytest.raises(RuntimeError):
        monitor.observe(0.9)
    monitor.start()
    states = [monitor.observe(s) for s in (0.9, 0.2, 0.1, 0.6, 0.2, 0.3, 0.1, 0.05, 0.49, 0.5, 0.1)]
    assert [str(s) for s in states] == [
        "tracking", "tracking", "tracking",  # two misses are not enough
        "tracking",  # a good score resets the count
        "tracking", "tracking", "lost", "lost", "lost",  # third consecutive miss: lost
        "tracking",  # exactly the threshold counts as found
        "tracking",
    ]
    assert monitor.low_score_frames == 1
    monitor.stop()
    assert monitor.state == "idle" and monitor.low_score_frames == 0


def test_relative_threshold_follows_the_tracks_own_score_level():
    high = LostMonitor(score_threshold=0.3, lost_frames=2, score_relative=0.6)
    high.start()
    assert high.threshold == 0.3  # no found frame yet: the fixed threshold alone
    for score in (0.8, 0.8, 0.8):
        assert high.observe(score) == "tracking"
    assert high.reference == pytest.approx(0.8) and high.threshold == pytest.approx(0.48)
    # 0.4 passes the fixed threshold but is half the track's level: two of them make it lost
    assert [str(high.observe(s)) for s in (0.4, 0.4)] == ["tracking", "lost"]
    assert high.reference == pytest.approx(0.8)  # misses do not pull the reference down
    assert high.observe(0.45) == "lost" and high.observe(0.5) == "tracking"

    low = LostMonitor(score_threshold=0.3, lost_frames=2, score_relative=0.6)
    low.start()
    for score in (0.45, 0.4, 0.4, 0.42):  # a target that scores low stays found at the same 0.4
        assert low.observe(score) == "tracking"
    assert low.threshold == 0.3  # 0.6 x its level is under the fixed threshold, which stays the floor
    low.stop()
    assert low.reference is None and low.threshold == 0.3

    off = LostMonitor(score_threshold=0.3, lost_frames=2)
    off.start()
    assert [str(off.observe(s)) for s in (0.9, 0.35, 0.35)] == ["tracking"] * 3


def test_track_state_is_a_string_enum_with_both_spellings():
    assert TrackState.lost is TrackState.LOST and TrackState("tracking") is TrackState.TRACKING
    assert f"{TrackState.IDLE}" == "idle" and TrackState.LOST == "lost"


def _maps(feat: int = 16):
    score = torch.full((1, 1, feat, feat), 0.05)
    size = torch.zeros(1, 2, feat, feat)
    offset = torch.zeros(1, 2, feat, feat)
    return score, size, offset


def test_decode_takes_the_peak_its_offset_and_size_and_reports_the_raw_score():
    score, size, offset = _maps()
    score[0, 0, 5, 9] = 0.8
    size[0, :, 5, 9] = torch.tensor([0.25, 0.125])
    offset[0, :, 5, 9] = torch.tensor([0.5, 0.25])
    box, conf = decode_response(score, size, offset)
    assert box == pytest.approx(((9 + 0.5) / 16, (5 + 0.25) / 16, 0.25, 0.125))
    assert conf == pytest.approx(0.8)


def test_window_prefers_the_peak_near_the_centre_but_keeps_its_raw_score():
    score, size, offset = _maps()
    score[0, 0, 0, 0] = 0.9  # strongest, but at the corner: the window all but removes it
    score[0, 0, 8, 7] = 0.6
    window = hann2d(16)
    assert window.shape == (1, 1, 16, 16) and float(window.min()) > 0
    (cx, cy, _, _), conf = decode_response(score, size, offset, window)
    assert (cx, cy) == pytest.approx((7 / 16, 8 / 16)) and conf == pytest.approx(0.6)
    (cx, cy, _, _), conf = decode_response(score, size, offset, None)  # while lost: no window
    assert (cx, cy) == (0.0, 0.0) and conf == pytest.approx(0.9)


def test_hann_window_is_symmetric_and_peaks_in_the_middle():
    window = hann2d(16)[0, 0]
    assert torch.allclose(window, window.flip(0)) and torch.allclose(window, window.T)
    assert float(window[7, 7]) == pytest.approx(float(window.max()))


def test_gating_by_mode_and_brightness():
    assert should_enhance(EnhanceMode.AUTO, 0.10, 0.25)
    assert not should_enhance(EnhanceMode.AUTO, 0.40, 0.25)
    assert should_enhance(EnhanceMode.ALWAYS, 0.90, 0.25)
    assert not should_enhance(EnhanceMode.NEVER, 0.01, 0.25)


def test_brightness_ignores_the_black_padding():
    frame = np.full((100, 100, 3), 180, np.uint8)
    crop, _, pad_mask = sample_target(frame, (0, 0, 20, 20), 4.0, 80)  # most of the crop is padding
    assert crop.mean() / 255 < 0.3
    assert crop_brightness(crop, pad_mask) == pytest.approx(180 / 255)
    assert crop_brightness(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), bool)) == 0.0


def test_config_from_dict_names_unknown_fields_and_round_trips():
    config = TrackerConfig(enhance_mode="never", lost_frames=3)
    assert TrackerConfig.from_dict(config.to_dict()) == config
    assert config.to_dict()["enhance_mode"] == "never"
    with pytest.raises(ValueError, match="score_treshold"):
        TrackerConfig.from_dict({"score_treshold": 0.2})


@pytest.mark.parametrize("field, value", [
    ("enhance_mode", "sometimes"), ("lost_frames", 0), ("lost_frames", 2.5), ("score_threshold", -0.1),
    ("enhance_threshold", 1.5), ("device", "gpu"), ("search_factor", 0.0), ("lost_search_factor", 2.0),
    ("min_box_size", float("inf")), ("checkpoint", ""), ("preset", None), ("size_rate", 0.0), ("size_rate", 1.5),
])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        TrackerConfig(**{field: value})
