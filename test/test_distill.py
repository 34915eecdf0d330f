"""NanoTrack feature distillation: the real teacher's grids, the loss falling, day-only pairs, resume."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mambatrack_ros.model.checkpoint import read_checkpoint
from mambatrack_ros.training.distill import FeatureDistillation, NanoTrackTeacher
from mambatrack_ros.training.runtime import Dist, Stage, TrainConfig, run
from mambatrack_ros.training.sampling import PairConfig, PairDataset
from mambatrack_ros.training.sources import ClipSource
from mambatrack_ros.training.tracker_stage import TrackerObjective
from test_training import moving_box_clip, optimise, small_model


@pytest.fixture(scope="module")
def teacher(shared_data) -> NanoTrackTeacher:
    return NanoTrackTeacher(shared_data / "models" / "nanotrack_v2")


def day_pairs(n: int = 16) -> PairDataset:
    source = ClipSource("box", [moving_box_clip()], max_gap=4)  # daylight clip: the teacher sees its crops
    return PairDataset([(source, 1.0)], PairConfig(dark_prob=1.0), length=n, seed=0, keep_day=True)


def test_teacher_features_sit_on_the_student_token_grids(teacher):
    rng = np.random.default_rng(0)
    crops = torch.from_numpy(rng.integers(0, 255, (2, 256, 256, 3), dtype=np.uint8))
    search = teacher(crops)
    assert search.shape == (2, teacher.channels, 16, 16)
    assert teacher(crops[:, :128, :128]).shape == (2, teacher.channels, 8, 8)
    assert not torch.allclose(search[0], search[1]), "different crops must give different features"


def test_the_student_sees_the_darkened_crop_and_the_teacher_the_day_crop():
    item = day_pairs()[0]
    assert item["has_day"] is True
    day = item["search_day"].float().mean() / 255
    assert item["search"].mean() < 0.7 * day, "dark_prob=1 must darken the student's crop only"


def test_distillation_loss_falls_and_only_day_pairs_count(teacher):
    model = small_model()
    distill = FeatureDistillation(teacher, model.config.embed_dim, layer=0)
    objective = TrackerObjective(model, distill=distill)
    batch = torch.utils.data.default_collate([day_pairs()[i] for i in range(4)])
    losses = optimise(objective, batch, steps=8, lr=3e-3, stat="Loss/distill")
    assert losses[-1] < losses[0] - 0.05, f"distillation loss did not fall: {losses}"

    batch["has_day"] = torch.zeros(4, dtype=torch.bool)
    loss, stats = objective(batch)
    assert stats["Loss/distill"] == 0.0
    loss.backward()  # the zero term keeps the graph whole


def test_a_layer_outside_the_encoder_is_refused(teacher):
    model = small_model()
    with pytest.raises(ValueError, match="distillation layer 5 out of range"):
        TrackerObjective(model, distill=FeatureDistillation(teacher, model.config.embed_dim, layer=5))


def test_resume_restores_the_distillation_head(tmp_path, teacher):
    def build(resumed, d: Dist) -> Stage:
        m = resumed if resumed is not None else small_model()
        torch.manual_seed(1)
        head = FeatureDistillation(teacher, m.config.embed_dim, layer=0)
        return Stage(m, TrackerObjective(m, distill=head), day_pairs(64), aux=head)

    def cfg(name: str, steps: int) -> TrainConfig:
        return TrainConfig(out=str(tmp_path / name), steps=steps, batch_size=2, log_every=1, ckpt_every_s=1e9,
                           threads=1)

    straight = read_checkpoint(run(cfg("straight", 3), build))["training"]
    first = run(cfg("split", 2), build)
    resumed = read_checkpoint(run(cfg("split", 3), build, resume=str(first)))["training"]
    for k, v in straight["aux"].items():
        torch.testing.assert_close(v, resumed["aux"][k], msg=f"distillation head {k} differs after resume")
