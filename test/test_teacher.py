"""Output distillation from a frozen tracker (``--teacher``): what it sees, what it pulls, what it refuses."""
from __future__ import annotations

import pytest
import torch
from test_training import SMALL, moving_box_clip, optimise, small_model

from mambatrack_ros.model.checkpoint import load_checkpoint, save_checkpoint
from mambatrack_ros.model.mambatrack import build_model
from mambatrack_ros.model.presets import get_preset
from mambatrack_ros.training.cli import _initial_model
from mambatrack_ros.training.runtime import TrainConfig
from mambatrack_ros.training.sampling import PairConfig, PairDataset
from mambatrack_ros.training.sources import ClipSource
from mambatrack_ros.training.teacher import OutputDistillation
from mambatrack_ros.training.tracker_stage import TrackerObjective


@pytest.fixture(scope="module")
def teacher_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("teacher") / "teacher.pt"
    save_checkpoint(path, small_model())
    return path


def batch_of(dark_prob: float, n: int = 4) -> dict:
    source = ClipSource("box", [moving_box_clip()], max_gap=4)
    pairs = PairDataset([(source, 1.0)], PairConfig(dark_prob=dark_prob, gray_prob=0.0), length=n, seed=0,
                        keep_day=True)
    return torch.utils.data.default_collate([pairs[i] for i in range(n)])


def copy_of_teacher(teacher_file) -> TrackerObjective:
    """A student that is the teacher's copy, learning from the teacher's answers only."""
    student = load_checkpoint(str(teacher_file), device="cpu").train()
    return TrackerObjective(student, teacher=OutputDistillation(teacher_file, torch.device("cpu")), gt_weight=0.0)


def test_a_copy_of_the_teacher_answers_as_it_does_by_day_and_not_at_night(teacher_file):
    """By day the student's fused features are the teacher's (nothing to learn); darkened, they are not."""
    objective = copy_of_teacher(teacher_file)
    _, day = objective(batch_of(dark_prob=0.0))
    _, night = objective(batch_of(dark_prob=1.0))
    assert day["Loss/teacher_feat"] < 1e-8, day
    assert night["Loss/teacher_feat"] > 1e-3, night
    assert night["Loss/teacher_box"] > day["Loss/teacher_box"]
    terms = ("Loss/teacher_feat", "Loss/teacher_score", "Loss/teacher_box")
    assert night["Loss/objective"] == pytest.approx(sum(night[k] for k in terms), rel=1e-5)  # --gt-weight 0


def test_the_teacher_terms_alone_pull_the_student_back_at_night(teacher_file):
    objective = copy_of_teacher(teacher_file)
    objective.model.backbone.stem.requires_grad_(False)  # random, its gradients explode; the layers after it learn
    losses = optimise(objective, batch_of(dark_prob=1.0), steps=10, lr=2e-3, stat="Loss/teacher_feat")
    assert losses[-1] < 0.8 * losses[0], f"the feature term did not fall: {losses}"


def test_the_teacher_is_frozen_and_not_in_the_objective(teacher_file):
    objective = copy_of_teacher(teacher_file)
    teacher = objective.teacher.teacher
    assert not any(p.requires_grad for p in teacher.parameters())
    assert not teacher.training
    ids = {id(p) for p in objective.parameters()}
    assert not any(id(p) in ids for p in teacher.parameters()), "the optimiser would train the teacher"
    assert all(key.startswith("model.") for key in objective.state_dict()), "the teacher would be checkpointed"


def test_a_student_on_another_grid_is_refused(teacher_file):
    other = build_model(get_preset("tiny").replace(**{**SMALL, "search_size": 192}))
    with pytest.raises(ValueError, match="search_size 192 != 256"):
        TrackerObjective(other, teacher=OutputDistillation(teacher_file, torch.device("cpu")))


def test_a_shallower_student_takes_the_first_layers_of_its_init(tmp_path):
    deep = build_model(get_preset("tiny").replace(**{**SMALL, "depth": 3}))
    path = tmp_path / "deep.pt"
    save_checkpoint(path, deep)
    student = _initial_model(TrainConfig(init=str(path), depth=2), None, torch.device("cpu"))
    assert len(student.backbone.layers) == 2
    for mine, theirs in zip(student.backbone.layers, deep.backbone.layers[:2]):
        assert torch.equal(mine.mixer.in_proj.weight, theirs.mixer.in_proj.weight)
