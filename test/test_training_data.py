"""Training-only dataset layouts, data specs, the enhancer stage and its image metrics, on generated files."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from test_training import optimise

from mambatrack_ros.datasets.training_sets import load_coco, load_lol_pairs, load_trackingnet, load_webuav3m
from mambatrack_ros.model.mambatrack import build_model
from mambatrack_ros.model.presets import get_preset
from mambatrack_ros.training.data_spec import TRACKER_KINDS, build_tracker_source, parse_spec, split_day_frames
from mambatrack_ros.training.enhancer_stage import (
    EnhancerData,
    EnhancerObjective,
    EnhancerPairs,
    enhance_uint8,
    held_out_pairs,
    image_scores,
)
from mambatrack_ros.training.image_metrics import gamma_correct, psnr, ssim
from mambatrack_ros.training.sources import PatchSource, pick_prompt
from mambatrack_ros.training.tracker_stage import train_only
from mambatrack_ros.types import GENERIC_PROMPT


def _img(path: Path, value: int = 120, size: tuple[int, int] = (64, 48)) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(value)
    cv2.imwrite(str(path), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))
    return path


def _boxes(path: Path, n: int) -> None:
    path.write_text("\n".join(f"{5 + i},6,20,{10 + i}" for i in range(n)) + "\n")


def test_trackingnet_layout_orders_frames_numerically(tmp_path):
    chunk = tmp_path / "TRAIN_0"
    for i in (0, 1, 2, 10):
        _img(chunk / "frames" / "seqA" / f"{i}.jpg", i)
    _boxes((chunk / "anno").mkdir(parents=True) or chunk / "anno" / "seqA.txt", 4)
    [seq] = load_trackingnet(tmp_path)
    assert [p.name for p in seq.frames] == ["0.jpg", "1.jpg", "2.jpg", "10.jpg"]
    assert seq.gt.shape == (4, 4) and seq.name == "TRAIN_0/seqA"


def test_webuav3m_prompt_is_language_else_class_name(tmp_path):
    for name, language in (("baseball_bat_3", ""), ("car_12", "a red car on the road")):
        folder = tmp_path / name
        for i in range(3):
            _img(folder / "img" / f"{i + 1:06d}.jpg", i)
        _boxes(folder / "groundtruth_rect.txt", 3)
        if language:
            (folder / "language.txt").write_text(language + "\n")
    seqs = {s.name: s for s in load_webuav3m(tmp_path)}
    assert seqs["baseball_bat_3"].language == "baseball bat"
    assert seqs["car_12"].language == "a red car on the road"


def test_coco_objects_skip_crowds_and_tiny_boxes(tmp_path):
    _img(tmp_path / "train2017" / "a.jpg")
    (tmp_path / "annotations").mkdir()
    (tmp_path / "annotations" / "instances_train2017.json").write_text(json.dumps({
        "images": [{"id": 1, "file_name": "a.jpg"}], "categories": [{"id": 3, "name": "car"}],
        "annotations": [{"image_id": 1, "category_id": 3, "bbox": [1, 2, 30, 20], "iscrowd": 0},
                        {"image_id": 1, "category_id": 3, "bbox": [1, 2, 30, 20], "iscrowd": 1},
                        {"image_id": 1, "category_id": 3, "bbox": [1, 2, 3, 20], "iscrowd": 0}]}))
    [obj] = load_coco(tmp_path)
    assert obj.box == (1.0, 2.0, 30.0, 20.0) and obj.class_name == "car" and obj.image.is_file()
    source = build_tracker_source(parse_spec(f"coco={tmp_path}", TRACKER_KINDS), None)
    pair = source.sample(np.random.default_rng(0))
    assert pair.prompt == "car" and pair.template.shape == (48, 64, 3)


def test_lol_pairs_match_by_number_and_split(tmp_path):
    for split in ("our485", "eval15"):
        for i in (1, 2):
            _img(tmp_path / split / "low" / f"{i}.png", i)
            _img(tmp_path / split / "high" / f"{i}.png", 10 + i)
    _img(tmp_path / "LOLv2" / "Train" / "Low" / "low00007.png")
    _img(tmp_path / "LOLv2" / "Train" / "Normal" / "normal00007.png")
    pairs = load_lol_pairs(tmp_path)
    assert sorted(p.split for p in pairs) == ["test", "test", "train", "train", "train"]
    assert all(p.low.stem.replace("low", "").lstrip("0") == p.normal.stem.replace("normal", "").lstrip("0")
               for p in pairs)


def test_data_specs_are_checked():
    assert parse_spec("synthetic", TRACKER_KINDS).weight == 1.0
    spec = parse_spec("seq=/data/UAV123:2.5", TRACKER_KINDS)
    assert (spec.kind, spec.path, spec.weight) == ("seq", "/data/UAV123", 2.5)
    with pytest.raises(ValueError, match="KIND one of"):
        parse_spec("imagenet=/x", TRACKER_KINDS)
    with pytest.raises(ValueError, match="needs a path"):
        parse_spec("coco", TRACKER_KINDS)
    assert parse_spec("seq=/data/a:b/c", TRACKER_KINDS).path == "/data/a:b/c", "a ':' followed by a folder"
    for text in ("seq=/data/UAV123:-1", "seq=/data/UAV123:abc", "seq=/data/UAV123:nan", "synthetic:inf", "day=/x:0"):
        with pytest.raises(ValueError, match=r"weight '.*' is not a number > 0"):
            parse_spec(text, TRACKER_KINDS + ("day",))


def test_prompt_fallbacks():
    assert pick_prompt("a white boat", "boat") == "a white boat"
    assert pick_prompt("", "boat") == "boat"
    assert pick_prompt("  ", "") == GENERIC_PROMPT


def test_patch_pairs_follow_the_warp():
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8), (7, 7), 0)
    pair = PatchSource("p", [img]).sample(np.random.default_rng(2))
    x, y, w, h = (int(round(v)) for v in pair.template_box)
    sx, sy, sw, sh = pair.search_box
    patch = pair.template[y:y + h, x:x + w].astype(float)
    warped = cv2.resize(pair.search[int(sy):int(sy + sh), int(sx):int(sx + sw)], (w, h)).astype(float)
    other = pair.template[(y + h // 2 + 40) % 60:(y + h // 2 + 40) % 60 + h, :w].astype(float)
    err = np.abs(patch - warped).mean()
    assert err < np.abs(patch - cv2.resize(other, (w, h))).mean(), "search box does not follow the warp"


def test_day_frames_hold_out_the_tail_of_each_sequence(tmp_path):
    for name in ("s1", "s2"):
        for i in range(10):
            _img(tmp_path / name / "img" / f"{i:04d}.jpg", i)
        _boxes(tmp_path / name / "groundtruth_rect.txt", 10)
    train, val = split_day_frames(parse_spec(f"day={tmp_path}", ("day",)))
    assert len(train) == 16 and len(val) == 4
    assert {p.name for p in val} == {"0008.jpg", "0009.jpg"}


def test_image_metrics():
    rng = np.random.default_rng(0)
    ref = cv2.GaussianBlur(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), (5, 5), 0)
    assert psnr(ref, ref) == float("inf") and ssim(ref, ref) == pytest.approx(1.0)
    noisy = np.clip(ref + rng.normal(0, 10, ref.shape), 0, 255).astype(np.uint8)
    assert 20 < psnr(noisy, ref) < 35 and ssim(noisy, ref) < 0.95
    dark = (ref * 0.2).astype(np.uint8)
    assert abs(gamma_correct(dark).mean() / 255 - 0.45) < 0.1


def test_enhancer_steps_lower_l1_and_scores_compare_to_gamma(tmp_path):
    torch.manual_seed(0)
    model = build_model(get_preset("tiny"))
    rng = np.random.default_rng(0)
    day = [cv2.GaussianBlur(rng.integers(0, 255, (96, 96, 3), dtype=np.uint8), (9, 9), 0) for _ in range(3)]
    data = EnhancerData(day, [])
    ds = EnhancerPairs(data, size=32, seed=0)
    batch = torch.utils.data.default_collate([ds[i] for i in range(4)])
    model.requires_grad_(False)
    model.mlle.requires_grad_(True)
    losses = optimise(EnhancerObjective(model), batch, steps=5, lr=2e-3)
    assert losses[-1] < losses[0], losses
    scores = image_scores(held_out_pairs(data, 2, size=32), lambda ims: enhance_uint8(model, ims, "cpu"))
    assert {"psnr_enhancer", "psnr_gamma", "psnr_input", "ssim_enhancer"} <= scores.keys()
    assert scores["psnr_gamma"] > scores["psnr_input"]


def test_enhancer_feature_term_trains_the_enhancer_only_and_keeps_the_stem_statistics():
    torch.manual_seed(0)
    model = build_model(get_preset("tiny"))
    rng = np.random.default_rng(1)
    day = [cv2.GaussianBlur(rng.integers(0, 255, (300, 300, 3), dtype=np.uint8), (9, 9), 0) for _ in range(2)]
    batch = torch.utils.data.default_collate([EnhancerPairs(EnhancerData(day, []), size=64, seed=0)[i]
                                              for i in range(2)])
    train_only(model, ["mlle"])  # as the stage builds it
    model.train()
    stats = {k: v.clone() for k, v in model.backbone.stem.state_dict().items()}
    objective = EnhancerObjective(model, feature_weight=2.0)
    loss, parts = objective(batch)
    assert {"l1", "feature"} <= parts.keys() and parts["feature"] > 0
    assert float(loss.detach()) == pytest.approx(parts["l1"] + 2.0 * parts["feature"], rel=1e-5)
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.mlle.parameters())
    assert all(p.grad is None for p in model.backbone.parameters())
    after = model.backbone.stem.state_dict()
    assert all(torch.equal(stats[k], after[k]) for k in stats)  # BatchNorm running stats untouched
    assert set(EnhancerObjective(model)(batch)[1]) == {"l1"}  # weight 0: stage 1 as before


def test_enhancer_feature_term_without_a_tracker_to_read_is_a_usage_error(tmp_path, capsys):
    from mambatrack_ros.training.cli import main

    cv2.imwrite(str(tmp_path / "0001.jpg"), np.full((64, 64, 3), 90, np.uint8))
    argv = ["enhancer", "--out", str(tmp_path / "run"), "--feature-weight", "1", "--data", f"day={tmp_path}"]
    assert main(argv) == 2
    assert "mambatrack-train: error: enhancer: --feature-weight needs --init" in capsys.readouterr().err


def test_enhancer_refuses_a_data_weight_it_would_ignore(tmp_path, capsys):
    from mambatrack_ros.training.cli import main

    assert main(["enhancer", "--out", str(tmp_path / "run"), "--data", f"day={tmp_path}:3"]) == 2
    assert "the enhancer draws all its images alike and takes no :WEIGHT" in capsys.readouterr().err


def test_enhancer_contact_sheet_has_three_views_per_photo():
    from mambatrack_ros.training.enhancer_stage import contact_sheet

    torch.manual_seed(0)
    model = build_model(get_preset("tiny"))
    rng = np.random.default_rng(3)
    photos = [rng.integers(0, 40, (90, 120, 3), dtype=np.uint8) for _ in range(2)]
    sheet, stats = contact_sheet(model, photos, width=64)
    assert sheet.shape[1] == 3 * 64 and sheet.shape[0] >= 2 * 48
    assert stats[0]["brightness_gamma"] > stats[0]["brightness_input"]
