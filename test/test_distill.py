"""Stem distillation: the v3 teacher on day crops, the loss falling, day-only pairs, the frozen-stem schedule."""
from __future__ import annotations

import pytest
import torch
from test_training import SMALL, moving_box_clip, optimise, small_model

from mambatrack_ros.model.ban import load_nanotrack_head
from mambatrack_ros.model.mambatrack import build_model
from mambatrack_ros.model.presets import get_preset
from mambatrack_ros.model.stems import load_nanotrack_stem
from mambatrack_ros.training.distill import StemDistillation
from mambatrack_ros.training.runtime import TrainConfig, param_groups
from mambatrack_ros.training.sampling import PairConfig, PairDataset
from mambatrack_ros.training.sources import ClipSource
from mambatrack_ros.training.tracker_stage import TrackerObjective, stem_schedule


@pytest.fixture(scope="module")
def v3_weights(shared_data):
    return shared_data / "models" / "nanotrack_pth" / "nanotrackv3.pth"


def day_pairs(n: int = 16) -> PairDataset:
    source = ClipSource("box", [moving_box_clip()], max_gap=4)  # daylight clip: the teacher sees its crops
    return PairDataset([(source, 1.0)], PairConfig(dark_prob=1.0), length=n, seed=0, keep_day=True)


def train_as_upstream(v3_weights, stat: str, distill_weight: float, response_weight: float = 0.0):
    """A student whose stem and ``ban`` head start as upstream's, 6 steps on darkened pairs with the term given
    weight (it leads the loss here): the objective, the batch and ``stat`` after each step.
    """
    model = small_model()
    load_nanotrack_stem(model.backbone.stem, v3_weights)
    load_nanotrack_head(model.backbone.ban.head, v3_weights, model.backbone.stem.neck)
    distill = StemDistillation(v3_weights, model.config.embed_dim, response=response_weight > 0)
    objective = TrackerObjective(model, distill=distill, distill_weight=distill_weight,
                                 response_weight=response_weight)
    batch = torch.utils.data.default_collate([day_pairs()[i] for i in range(4)])
    return objective, batch, optimise(objective, batch, steps=6, lr=1e-3, stat=stat)


def test_the_student_sees_the_darkened_crop_and_the_teacher_the_day_crop():
    item = day_pairs()[0]
    assert item["has_day"] is True
    day = item["search_day"].float().mean() / 255
    assert item["search"].mean() < 0.7 * day, "dark_prob=1 must darken the student's crop only"


@pytest.mark.parametrize("stat, weights, first_over, fall", [
    ("Loss/distill", dict(distill_weight=50.0), 0.02, 0.01),  # the stem's features
    ("Loss/distill_response", dict(distill_weight=0.0, response_weight=50.0), 0.0, 0.005),  # the ban aid's map
])
def test_a_student_starting_as_upstream_is_pulled_back_after_darkening(v3_weights, stat, weights, first_over, fall):
    """Darkened crops move the pretrained student off the day teacher; the term alone brings it back, and a batch
    without day crops gives a zero term on a whole graph.
    """
    objective, batch, losses = train_as_upstream(v3_weights, stat, **weights)
    assert first_over < losses[0], "darkened crops must move the student off the day teacher"
    assert losses[-1] < losses[0] - fall, f"{stat} did not fall: {losses}"

    batch["has_day"] = torch.zeros(4, dtype=torch.bool)
    loss, stats = objective(batch)
    assert stats[stat] == 0.0
    loss.backward()  # the zero term keeps the graph whole


def test_response_distillation_needs_the_ban_aid(v3_weights):
    model = build_model(get_preset("tiny").replace(**SMALL, match="pixelwise"))
    with pytest.raises(ValueError, match="needs the ban matching aid"):
        TrackerObjective(model, distill=StemDistillation(v3_weights, 96, response=True), response_weight=1.0)


def test_the_teacher_is_not_saved_with_the_distillation_state(v3_weights):
    distill = StemDistillation(v3_weights, 96)
    assert dict(distill.state_dict()) == {}, "identity projection, frozen teacher: nothing to resume"
    assert set(StemDistillation(v3_weights, 128).state_dict()) == {"proj.weight", "proj.bias"}


def test_the_stem_is_frozen_then_trained_at_its_own_rate():
    model = small_model()
    objective = TrackerObjective(model)
    at_step = stem_schedule(model, freeze_steps=3)
    at_step(0)
    cfg = TrainConfig(lr=1e-3, stem_lr_mult=0.1, backbone_lr_mult=1.0)
    groups = param_groups(objective, cfg, scheduled=("model.backbone.stem.",))
    pretrained = [*model.backbone.stem.parameters(), *model.backbone.ban.head.parameters()]
    in_stem_groups = {id(p) for g in groups if g["name"].startswith("stem") for p in g["params"]}
    assert in_stem_groups == {id(p) for p in pretrained}, \
        "the frozen stem must still be in the optimiser, to be unfrozen later, with the ban aid's NanoTrack head"
    assert all(g["lr"] == pytest.approx(1e-4) for g in groups if g["name"].startswith("stem"))
    assert not any(p.requires_grad for p in model.backbone.stem.parameters())
    at_step(2)
    assert not any(p.requires_grad for p in model.backbone.stem.parameters())
    at_step(3)
    assert all(p.requires_grad for p in model.backbone.stem.parameters())
