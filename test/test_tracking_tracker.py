"""The Tracker end to end with the real tiny network (random weights from a checkpoint in tmp_path).

Random weights say nothing about accuracy, so these tests check what the runtime decides and computes:
states, the search region it crops, when the enhancer runs, how often the prompt is encoded, validation and
determinism. Scores with a known outcome come from the thresholds (a score is always >= 0 and < 1).
"""
from __future__ import annotations

import copy
import logging

import numpy as np
import pytest
import torch

from mambatrack_ros.model.checkpoint import load_checkpoint, save_checkpoint
from mambatrack_ros.model.mambatrack import build_model
from mambatrack_ros.model.presets import get_preset
from mambatrack_ros.tracking.crops import sample_target
from mambatrack_ros.tracking.tracker import Tracker, TrackerConfig, TrackResult, TrackState
from mambatrack_ros.types import GENERIC_PROMPT

BOX = (140.0, 90.0, 36.0, 28.0)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "tiny_random.pt"
    save_checkpoint(path, build_model(get_preset("tiny")))
    return str(path)


@pytest.fixture(scope="module")
def model(checkpoint) -> torch.nn.Module:
    """One network for the tests that do not test loading; trackers keep no state in it."""
    return load_checkpoint(checkpoint)


def make_tracker(model: torch.nn.Module, **changes) -> Tracker:
    """A CPU tracker on the shared network; the enhancer is off unless a test is about it (it is slow), and so is
    the size calibration, so that the reported box is the one the next crop is cut around (the crops are checked).
    """
    changes.setdefault("enhance_mode", "never")
    changes.setdefault("size_calibration", 0.0)
    return Tracker(TrackerConfig(device="cpu", **changes), model=model)


def scene(level: int, shift: int = 0, seed: int = 0) -> np.ndarray:
    """A 240x320 textured frame of mean ``level`` with a brighter target box moved ``shift`` px right."""
    rng = np.random.default_rng(seed)
    frame = np.clip(rng.normal(level, level * 0.3 + 1, (240, 320, 3)), 0, 255).astype(np.uint8)
    x, y, w, h = (int(v) for v in BOX)
    frame[y:y + h, x + shift:x + shift + w] = np.clip(level * 1.8 + 20, 0, 255)
    return frame


def count_calls(monkeypatch, obj, name: str) -> list[int]:
    """Wrap the real method ``obj.name`` (for this test only) so its calls are counted."""
    counter = [0]
    original = getattr(obj, name)

    def counted(*args, **kwargs):
        counter[0] += 1
        return original(*args, **kwargs)

    monkeypatch.setattr(obj, name, counted)
    return counter


def test_life_cycle_idle_tracking_reset(checkpoint):
    tracker = Tracker(TrackerConfig(checkpoint=checkpoint, device="cpu", enhance_mode="never"))
    assert tracker.state is TrackState.IDLE and tracker.device == "cpu"
    with pytest.raises(RuntimeError, match="initialize"):
        tracker.update(scene(120))
    first = tracker.initialize(scene(120), BOX, prompt="a grey car")
    assert isinstance(first, TrackResult) and first.state is TrackState.TRACKING and first.box == BOX
    assert set(first.timings_ms) == {"crop", "enhance", "network", "post", "total"}
    for shift in (2, 4, 6):
        result = tracker.update(scene(120, shift))
        x, y, w, h = result.box
        assert result.state in (TrackState.TRACKING, TrackState.LOST)
        assert 0 <= x and 0 <= y and x + w <= 320 and y + h <= 240 and min(w, h) >= 4.0
        assert 0.0 <= result.score <= 1.0
        assert set(result.timings_ms) == {"crop", "enhance", "network", "post", "total"}
        assert all(v >= 0 for v in result.timings_ms.values())
        assert result.enhanced_crop is None
    tracker.reset()
    assert tracker.state is TrackState.IDLE and tracker.prompt == "a grey car"
    with pytest.raises(RuntimeError):
        tracker.update(scene(120))


def test_a_small_target_keeps_its_size(model):
    """A 6x5 px ROI (a car seen from high up) is tracked at its size, not blown up to OSTrack's 10 px floor."""
    roi = (150.0, 110.0, 6.0, 5.0)
    assert make_tracker(model).initialize(scene(120), roi).box == roi
    assert make_tracker(model, min_box_size=10.0).initialize(scene(120), roi).box[2:] == (10.0, 10.0)


def test_auto_device_prefers_cuda(model):
    tracker = Tracker(TrackerConfig(device="auto"), model=model)
    assert tracker.device == ("cuda" if torch.cuda.is_available() else "cpu")
    assert next(tracker.model.parameters()).device.type == tracker.device


def test_same_frames_give_the_same_boxes(checkpoint):
    runs = []
    for _ in range(2):
        tracker = Tracker(TrackerConfig(checkpoint=checkpoint, device="cpu", enhance_mode="never"))
        tracker.initialize(scene(100), BOX, prompt="white van")
        runs.append([tracker.update(scene(100, s)) for s in (3, 6, 9)])
    assert [(r.box, r.score, r.state) for r in runs[0]] == [(r.box, r.score, r.state) for r in runs[1]]


def test_lost_widens_the_search_and_recovers_when_the_score_returns(model):
    # score_threshold 1.0: every frame is a miss. The sigmoid score is always below 1.
    tracker = make_tracker(model, score_threshold=1.0, lost_frames=3, enhance_mode="never",
                           search_factor=4.0, lost_search_factor=7.0, redetect_windows=0)
    tracker.initialize(scene(120), BOX)
    states = [tracker.update(scene(120, 4)).state for _ in range(2)]
    assert states == [TrackState.TRACKING, TrackState.TRACKING]
    lost = tracker.update(scene(120, 4))
    assert lost.state is TrackState.LOST and lost.low_score_frames == 3
    assert lost.box == BOX  # no frame was confident: the last confident box is the initial one
    # While lost, the search is 7x the last confident box, centred on it, exactly.
    frame = scene(120, 8)
    still_lost = tracker.update(frame, want_enhanced=True)
    assert still_lost.state is TrackState.LOST and not still_lost.enhanced
    np.testing.assert_array_equal(still_lost.enhanced_crop, sample_target(frame, BOX, 7.0, 256)[0])
    # The score returns (any score is >= 0): found again at once, the miss count cleared.
    tracker.reconfigure(tracker.config.replace(score_threshold=0.0))
    found = tracker.update(scene(120, 8))
    assert found.state is TrackState.TRACKING and found.low_score_frames == 0
    # Tracking again: the search is 4x around the box just found.
    frame = scene(120, 8)
    result = tracker.update(frame, want_enhanced=True)
    np.testing.assert_array_equal(result.enhanced_crop, sample_target(frame, found.box, 4.0, 256)[0])


def test_enhancer_runs_on_dark_crops_only_in_auto_mode(model, monkeypatch):
    tracker = make_tracker(model, enhance_mode="auto", enhance_threshold=0.25)
    calls = count_calls(monkeypatch, model, "enhance")
    tracker.initialize(scene(150), BOX)
    assert calls[0] == 1  # the template, once, so the first dark frame costs no more than the others
    bright = tracker.update(scene(150, 2), want_enhanced=True)
    assert not bright.enhanced and bright.brightness > 0.25 and calls[0] == 1
    assert bright.enhanced_crop.dtype == np.uint8 and bright.enhanced_crop.shape == (256, 256, 3)
    dark = tracker.update(scene(25, 4), want_enhanced=True)
    assert dark.enhanced and dark.brightness < 0.25 and calls[0] == 2
    plain = sample_target(scene(25, 4), bright.box, 4.0, 256)[0]
    assert dark.enhanced_crop.shape == (256, 256, 3) and not np.array_equal(dark.enhanced_crop, plain)


@pytest.mark.parametrize("mode, expected", [("always", True), ("never", False)])
def test_forced_enhancer_modes(model, monkeypatch, mode, expected):
    tracker = make_tracker(model, enhance_mode=mode)
    calls = count_calls(monkeypatch, model, "enhance")
    tracker.initialize(scene(25), BOX)
    results = [tracker.update(scene(level, 2)) for level in (25, 200)]
    assert [r.enhanced for r in results] == [expected, expected]
    assert calls[0] == (3 if expected else 0)


def test_prompt_is_encoded_once_per_change_and_the_template_is_kept(model, monkeypatch):
    tracker = make_tracker(model)
    calls = count_calls(monkeypatch, model, "encode_prompt")
    tracker.initialize(scene(120), BOX)
    assert calls[0] == 0
    tracker.set_prompt("red boat on the left")
    tracker.set_prompt("red boat on the left ")  # same text
    changed = tracker.update(scene(120, 3))
    tracker.update(scene(120, 3))
    assert calls[0] == 1
    tracker.initialize(scene(120), BOX)  # prompt=None keeps the prompt
    assert calls[0] == 1 and tracker.prompt == "red boat on the left"
    tracker.set_prompt("")
    tracker.update(scene(120, 3))
    tracker.update(scene(120, 3))
    assert calls[0] == 2 and tracker.prompt == ""  # no prompt: the generic one, encoded once for this network
    # Same template, same prompt from the start: the same first answer as after the change.
    fresh = make_tracker(model)
    fresh.initialize(scene(120), BOX, prompt="red boat on the left")
    again = fresh.update(scene(120, 3))
    assert (again.box, again.score) == (changed.box, changed.score)


def test_an_empty_prompt_tracks_as_the_generic_prompt_training_uses(model):
    """Training gives every target without a description GENERIC_PROMPT; the network never ran without one."""
    answers = []
    for prompt in ("", GENERIC_PROMPT):
        tracker = make_tracker(model)
        tracker.initialize(scene(120), BOX, prompt=prompt)
        result = tracker.update(scene(120, 3))
        answers.append((result.box, result.score))
    assert answers[0] == answers[1]


def test_prompt_changes_the_answer(model):
    answers = []
    for prompt in ("", "a swimmer", "a truck"):
        tracker = make_tracker(model)
        tracker.initialize(scene(120), BOX, prompt=prompt)
        result = tracker.update(scene(120, 3))
        answers.append((result.box, result.score))  # the language reaches the output: box or score moves
    assert len(set(answers)) == 3


def test_bad_frames_are_rejected_naming_the_problem(model):
    tracker = make_tracker(model)
    bad = [(np.zeros((240, 320, 3), np.float32), "dtype"), (np.zeros((240, 320), np.uint8), "shape"),
           (np.zeros((240, 320, 4), np.uint8), "shape"), (np.zeros((0, 320, 3), np.uint8), "empty"),
           ([[0, 0, 0]], "numpy")]
    for frame, match in bad:
        with pytest.raises(ValueError, match=match):
            tracker.initialize(frame, BOX)
    assert tracker.state is TrackState.IDLE
    tracker.initialize(scene(120), BOX)
    for frame, match in bad:
        with pytest.raises(ValueError, match=match):
            tracker.update(frame)
    assert tracker.update(scene(120)).state is TrackState.TRACKING  # still usable


def test_a_frame_of_another_size_than_the_first_is_refused_and_the_track_kept(model):
    tracker = make_tracker(model)
    tracker.initialize(scene(120), BOX)
    with pytest.raises(ValueError, match="frame is 160x120, but the track started on 320x240: initialize again"):
        tracker.update(np.ascontiguousarray(scene(121)[::2, ::2]))
    assert tracker.update(scene(121)).state is TrackState.TRACKING


@pytest.mark.parametrize("box, match", [
    ((400.0, 10.0, 20.0, 20.0), "outside"), ((-30.0, 10.0, 20.0, 20.0), "outside"),
    ((10.0, 10.0, 0.0, 20.0), "width"), ((10.0, 10.0, 20.0), "box"),
    ({10.0, 12.0, 20.0, 22.0}, "four numbers"), ("1234", "four numbers"), (b"\x10\x10\x20\x20", "four numbers"),
    ((True, True, True, True), "four numbers"), ((0.0, 0.0, 1e160, 1e160), "too large"),
])
def test_bad_boxes_are_rejected_naming_the_box(model, box, match):
    tracker = make_tracker(model)
    with pytest.raises(ValueError, match=match):
        tracker.initialize(scene(120), box)
    assert tracker.state is TrackState.IDLE


def test_reconfigure_keeps_the_track_and_rejects_a_missing_checkpoint(model):
    tracker = make_tracker(model)
    tracker.initialize(scene(120), BOX, prompt="kayak")
    tracker.reconfigure(tracker.config.replace(enhance_mode="always", lost_frames=9))
    result = tracker.update(scene(120, 2))
    assert result.enhanced and tracker.state is TrackState.TRACKING and tracker.prompt == "kayak"
    with pytest.raises(Exception, match="missing.pt"):
        tracker.reconfigure(tracker.config.replace(checkpoint="/nonexistent/missing.pt"))
    assert tracker.config.checkpoint == "tiny" and tracker.config.lost_frames == 9


def test_a_config_that_is_not_a_tracker_config_is_named(model):
    tracker = make_tracker(model)
    tracker.initialize(scene(120), BOX)
    for wrong in (None, {"score_threshold": 0.5}):
        with pytest.raises(TypeError, match="expected a TrackerConfig, got"):
            tracker.reconfigure(wrong)
    assert tracker.state is TrackState.TRACKING and tracker.config.score_threshold == 0.3
    with pytest.raises(TypeError, match="from_dict"):
        Tracker({"device": "cpu"}, model=model)


@pytest.mark.parametrize("prompt", ["red\tboat", "red\x1b[31mboat", "boat\nsecond line"])
def test_a_prompt_with_control_characters_is_refused_and_the_old_one_kept(model, prompt):
    tracker = make_tracker(model)
    tracker.initialize(scene(120), BOX, prompt="kayak")
    with pytest.raises(ValueError, match="control characters"):
        tracker.set_prompt(prompt)
    assert tracker.prompt == "kayak"


def test_non_finite_network_output_counts_as_a_miss_at_the_previous_box(model, caplog):
    broken = copy.deepcopy(model)
    with torch.no_grad():
        for parameter in broken.parameters():
            parameter.fill_(float("nan"))
    tracker = make_tracker(broken, lost_frames=2)
    tracker.initialize(scene(120), BOX)
    with caplog.at_level(logging.WARNING, logger="mambatrack_ros.tracking.tracker"):
        results = [tracker.update(scene(120, 2)) for _ in range(3)]
    assert [r.score for r in results] == [0.0, 0.0, 0.0]
    assert [r.box for r in results] == [BOX, BOX, BOX]
    assert [r.state for r in results] == [TrackState.TRACKING, TrackState.REDETECTING, TrackState.REDETECTING]
    assert sum("non-finite" in r.getMessage() for r in caplog.records) == 1


def test_an_injected_model_stays_trainable(checkpoint):
    """Training validates through the Tracker mid-training: tracking must not turn parameters into
    inference tensors."""
    model = load_checkpoint(checkpoint)
    tracker = Tracker(TrackerConfig(device="cpu", enhance_mode="never"), model=model)
    tracker.initialize(scene(120), BOX, prompt="boat")
    tracker.update(scene(120, 2))
    tracker.reconfigure(tracker.config.replace(device="cpu", score_threshold=0.5))
    model.train()
    out = model(torch.rand(1, 3, 128, 128), torch.rand(1, 3, 256, 256))
    out["score_map"].mean().backward()
    assert any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in model.parameters())


@pytest.mark.parametrize("power", [1.0, 0.5])
def test_size_calibration_rescales_the_reported_box_only(power):
    """The first frame searched again as a tracked frame is the calibration's own search, so its reported box takes
    the given size under full calibration and the geometric mean of the given and predicted sizes under half, about
    the same centre. Later frames are scaled by the same factors, and the track itself (scores, states, the boxes
    before scaling) is the uncalibrated one's. The shipped weights, so that the prediction lands on the target.
    """
    frames, shipped = [scene(120), scene(120), scene(120, 4)], load_checkpoint("tiny")
    plain, calibrated = make_tracker(shipped), make_tracker(shipped, size_calibration=power)
    assert plain.initialize(frames[0], BOX).size_scale == (1.0, 1.0)
    start = calibrated.initialize(frames[0], BOX)
    first = plain.update(frames[1])
    ratios = [BOX[side] / first.box[side] for side in (2, 3)]
    assert all(1 / 1.5 < r < 1.5 and abs(r - 1) > 1e-3 for r in ratios), first.box  # a bias, 10x the tolerance
    assert start.size_scale == pytest.approx([r ** power for r in ratios], rel=1e-4)
    pairs = [(first, calibrated.update(frames[1]))] + [(plain.update(f), calibrated.update(f)) for f in frames[2:]]
    for raw, got in pairs:
        assert got.score == raw.score and got.state is raw.state
        for side, ratio in zip((2, 3), ratios):
            assert got.box[side] == pytest.approx(raw.box[side] * ratio ** power, rel=1e-4)
            centre = raw.box[side - 2] + raw.box[side] / 2
            assert got.box[side - 2] + got.box[side] / 2 == pytest.approx(centre, abs=1e-3)
