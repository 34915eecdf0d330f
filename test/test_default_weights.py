"""The committed default weights really track: a guard for every update of `mambatrack_ros/weights/tiny.pt`.

On the demo's flight (seed 7) and two held-out flights like it (never trained on), the shipped `tiny` with the
default runtime settings must score well above a box that stands still at the first ground truth. Both
figures are computed here from the same frames, so the test fails if new weights stop following the target.
"""
from __future__ import annotations

import numpy as np
import pytest

from mambatrack_ros.evaluation.metrics import aggregate, ope_scores
from mambatrack_ros.model.checkpoint import load_checkpoint
from mambatrack_ros.synthetic.night_flight import NightFlightConfig, generate_sequence
from mambatrack_ros.tracking.tracker import TrackerConfig
from mambatrack_ros.training.sources import Clip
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
