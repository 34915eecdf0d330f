"""The committed default weights really track: a guard for every update of `mambatrack_ros/weights/tiny.pt`.

On the demo's flight (seed 7) and two held-out flights like it, and on a real evaluation-only clip plain
and darkened (never trained on), the shipped `tiny` with the default runtime settings must score well above
a box that stands still at the first ground truth. Both figures are computed here from the same frames, so
the test fails if new weights stop following the target.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mambatrack_ros.datasets.darken import SequenceDarkener
from mambatrack_ros.datasets.sequences import load_sequence
from mambatrack_ros.evaluation.metrics import aggregate, iou, ope_scores
from mambatrack_ros.evaluation.runner import sequence_seed
from mambatrack_ros.model.checkpoint import load_checkpoint
from mambatrack_ros.synthetic.night_flight import NightFlightConfig, generate_sequence
from mambatrack_ros.tracking.tracker import Tracker, TrackerConfig, TrackState
from mambatrack_ros.training.sources import Clip, read_rgb
from mambatrack_ros.training.validation import validate_tracker

SEEDS = (7, 900100, 900101)  # the demo flight and two test flights of the model card
MARGIN = 0.25  # AUC above standing still: v2 is about 0.5 above, v1 was about 0.13 above


@pytest.fixture(scope="module")
def flights() -> list[Clip]:
    config = NightFlightConfig(fps=10.0, target="vehicle")
    return [Clip(s.name, list(s.frames), s.boxes, s.prompt, daylight=False)
            for s in (generate_sequence(config, seed) for seed in SEEDS)]


def test_shipped_tiny_follows_the_target_on_night_flights(flights):
    tracked = validate_tracker(load_checkpoint("tiny"), flights, config=TrackerConfig(device="cpu"))["auc"]
    still = aggregate([ope_scores(np.repeat(c.boxes[:1], len(c.boxes), axis=0), c.boxes) for c in flights]).auc
    assert tracked > still + MARGIN, (tracked, still)


REAL_CLIP = ("tracking_eval", "uav123_10fps_building5", 60)  # evaluation-only: never trained or tuned on
REAL_MARGIN = 0.3


@pytest.mark.parametrize("darkened", [False, True], ids=["plain", "darkened"])
def test_shipped_tiny_follows_a_real_held_out_clip(shared_data, darkened):
    folder, name, frames = REAL_CLIP
    seq = load_sequence(shared_data / folder / name)
    images = [read_rgb(p) for p in seq.frames[:frames]]
    if darkened:  # as mambatrack-eval --protocol darkened does it
        darkener = SequenceDarkener(sequence_seed(0, name))
        images = [darkener(image, i) for i, image in enumerate(images)]
    clip = Clip(name, images, seq.gt[:frames], "", daylight=not darkened)
    tracked = validate_tracker(load_checkpoint("tiny"), [clip], config=TrackerConfig(device="cpu"))["auc"]
    still = ope_scores(np.repeat(clip.boxes[:1], len(clip.boxes), axis=0), clip.boxes).auc
    assert tracked > still + REAL_MARGIN, (tracked, still)


def _track(tracker, frames, first_box, prompt):
    tracker.initialize(frames[0], first_box, prompt=prompt)
    return [tracker.update(frame) for frame in frames[1:]]


REDETECT_FLIGHT = NightFlightConfig(num_frames=100, fps=10.0, target="vehicle", out_of_view=True,
                                    out_of_view_frames=15, occlusion=False)
REDETECT_SEEDS = range(930005, 930010)  # test flights, never trained or tuned on


@pytest.fixture
def one_thread():
    """The tracker is chaotic over a long loss: pin the thread count so the float sums, hence the run, repeat."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_redetection_finds_the_target_again_after_it_left_the_view(one_thread):
    """While the target is away the frames are black, so every flight surely loses it and searches the windows;
    then it must be held again within 10 frames of its return (the issue's target) on at least 2 of the 5.

    Why not one flight: after a loss the shipped weights are chaotic. A rounding change alone (another thread
    count, or the fused conv kernel against torch's) moved single flights between recovering in 3 frames and
    not at all: 2, 3 and 4 of these 5 recovered within 10 frames in three such runs.
    """
    model, recovered = load_checkpoint("tiny"), {}
    for seed in REDETECT_SEEDS:
        seq = generate_sequence(REDETECT_FLIGHT, seed)
        away = np.flatnonzero(np.isnan(seq.boxes[:, 0]))
        back = int(away[-1]) + 1  # the first frame it is in view again
        frames = [np.zeros_like(f) if i in away else f for i, f in enumerate(seq.frames)]
        tracker = Tracker(TrackerConfig(device="cpu", redetect_windows=2), model=model)
        results = [None] + _track(tracker, frames, tuple(seq.boxes[0]), seq.prompt)
        assert results[back - 1].state is TrackState.REDETECTING, (seed, results[back - 1].state)
        assert any(r.searched for r in results[away[0]:back]), f"{seed}: no window searched while it was away"
        held = [i for i in range(back, len(seq)) if results[i].state is TrackState.TRACKING
                and iou(np.array([results[i].box]), seq.boxes[i:i + 1])[0] > 0.3]
        recovered[seed] = held[0] - back if held else None
    assert sum(n is not None and n <= 10 for n in recovered.values()) >= 2, recovered


def test_redetection_never_fires_while_the_target_is_held(one_thread):
    seq = generate_sequence(NightFlightConfig(num_frames=60, fps=10.0, target="vehicle", occlusion=False), 930010)
    model, runs = load_checkpoint("tiny"), []
    for windows in (0, 4):
        tracker = Tracker(TrackerConfig(device="cpu", redetect_windows=windows), model=model)
        runs.append(_track(tracker, list(seq.frames), tuple(seq.boxes[0]), seq.prompt))
    held = next((i for i, r in enumerate(runs[1]) if r.state.is_lost), len(runs[1]))
    assert held >= 30, "the flight has a long stretch where the target is held"
    assert not any(r.searched for r in runs[1][:held]), "no window searched while tracking"
    assert [r.box for r in runs[0][:held + 1]] == [r.box for r in runs[1][:held + 1]], "the same track until lost"
