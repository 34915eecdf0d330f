"""`mambatrack-train` as a user meets it: a mistake is a one-line error (exit 2), never a traceback, and nothing
it writes is silently wrong (a resumed run with other options, a reused run folder, a stale render cache, an
export of the wrong stage).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from test_training import _write_sequence, moving_box_clip, small_model

from mambatrack_ros.model.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from mambatrack_ros.training.cli import main
from mambatrack_ros.training.runtime import TrainConfig
from mambatrack_ros.training.teacher import OutputDistillation


def error_of(argv: list[str], capsys) -> str:
    """The last line a refused command writes (argparse's usage error or main's), after exit status 2."""
    try:
        status = main(argv)
    except SystemExit as exc:
        status = exc.code
    err = capsys.readouterr().err
    assert status == 2, err[-2000:]
    assert "Traceback" not in err
    return err.strip().splitlines()[-1]


@pytest.mark.parametrize("argv, message", [
    (["tracker", "--steps", "0"], "--steps: expected an integer >= 1"),
    (["tracker", "--steps", "-5"], "--steps: expected an integer >= 1"),
    (["tracker", "--batch-size", "0"], "--batch-size: expected an integer >= 1"),
    (["tracker", "--log-every", "0"], "--log-every: expected an integer >= 1"),
    (["tracker", "--val-frames", "1"], "--val-frames: expected 0 (all frames) or an integer >= 2"),
    (["tracker", "--val-frames", "-3"], "--val-frames: expected 0 (all frames) or an integer >= 2"),
    (["tracker", "--val-seqs", "-1"], "--val-seqs: expected an integer >= 0"),
    (["tracker", "--depth", "-1"], "--depth: expected an integer >= 0"),
    (["tracker", "--dark-prob", "1.5"], "--dark-prob: expected a finite number in [0, 1]"),
    (["tracker", "--enhance-prob", "nan"], "--enhance-prob: expected a finite number in [0, 1]"),
    (["enhancer", "--mild-prob", "2"], "--mild-prob: expected a finite number in [0, 1]"),
    (["enhancer", "--crop", "0"], "--crop: expected an integer from 16 to 2048"),
    (["enhancer", "--crop", "100000"], "--crop: expected an integer from 16 to 2048"),
    (["render", "cache", "--seeds", "5:3"], "--seeds: expected FIRST:END with END above FIRST"),
    (["sheet", "enh.pt", "photos", "--count", "0"], "--count: expected an integer >= 1"),
])
def test_bad_values_are_usage_errors_before_anything_runs(argv, message, capsys):
    assert message in error_of(argv, capsys)


def test_a_new_run_refuses_a_folder_that_holds_files(tmp_path, capsys):
    """Its last.pt and history would be overwritten and the old run's best.pt left, for export to take."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "best.pt").write_bytes(b"an older run's")
    new = ["tracker", "--out", str(out), "--data", f"seq={tmp_path / 'none'}"]
    assert error_of(new, capsys).endswith(f"--out {out} is not empty (best.pt): continue that run with --resume "
                                          "auto, or give another --out")
    assert "holds no last.pt to resume" in error_of([*new, "--resume", "auto"], capsys)
    assert error_of([*new, "--out", str(out / "best.pt")], capsys).endswith("is a file, not a run folder")
    assert "is a folder; give its last.pt" in error_of([*new, "--resume", str(out)], capsys)


def test_resume_with_other_stage_options_is_refused_and_cadence_may_change(tmp_path, capsys):
    seq = _write_sequence(tmp_path / "seq", moving_box_clip())
    run = ["tracker", "--out", str(tmp_path / "run"), "--batch-size", "1", "--threads", "1", "--log-every", "1",
           "--lr-drop-at", "5", "--data", f"seq={seq}", "--val", str(seq), "--val-frames", "3", "--resume", "auto"]
    assert main([*run, "--steps", "1"]) == 0
    err = error_of([*run[:-4], "--val-frames", "4", "--dark-prob", "0.2", "--resume", "auto"], capsys)
    assert "(--dark-prob 0.5 -> 0.2, --val-frames 3 -> 4)" in err
    assert main([*run, "--steps", "2", "--log-every", "2", "--ckpt-every-s", "60"]) == 0
    state = read_checkpoint(tmp_path / "run" / "last.pt")["training"]
    assert state["step"] == 2 and state["config"]["val_frames"] == 3


def _checkpoint(path: Path, stage: str) -> Path:
    return save_checkpoint(path, small_model(), extra={"training": {
        "config": TrainConfig(stage=stage).to_dict(), "step": 1, "history": {"val": []}}})


def test_export_refuses_an_enhancer_checkpoint_a_folder_its_own_input_and_names_a_bad_card(tmp_path, capsys):
    tracker, enhancer = _checkpoint(tmp_path / "trk.pt", "tracker"), _checkpoint(tmp_path / "enh.pt", "enhancer")
    assert "checkpoint of the 'enhancer' stage, its tracker untrained" in error_of(
        ["export", str(enhancer), str(tmp_path / "release.pt")], capsys)
    folder = tmp_path / "weights"
    folder.mkdir()
    assert "is a folder; give the release file's name" in error_of(["export", str(tracker), str(folder)], capsys)
    assert not list(tmp_path.rglob("*.tmp")), "no half-written file is left"
    assert "is an input of this export" in error_of(["export", str(tracker), str(tracker)], capsys)
    assert "training" in read_checkpoint(tracker), "the input keeps its training state"
    card = tmp_path / "card.json"
    card.write_text("{bad")
    assert f"--card {card}: Expecting" in error_of(["export", str(tracker), str(folder / "r.pt"), "--card",
                                                    str(card)], capsys)
    assert main(["export", str(tracker), str(folder / "r.pt"), "--enhancer", str(enhancer)]) == 0


def test_render_refuses_a_cache_of_other_settings(tmp_path, capsys):
    cache = tmp_path / "cache"
    assert main(["render", str(cache), "--seeds", "3:4", "--frames", "3"]) == 0
    meta = json.loads((cache / "3.json").read_text())
    assert meta["settings"]["num_frames"] == 3 and meta["settings"]["target"] == "random"
    err = error_of(["render", str(cache), "--seeds", "3:5", "--frames", "4", "--target", "person"], capsys)
    assert "3.json: was rendered with num_frames 3 (asked 4), target 'random' (asked 'person')" in err
    assert not (cache / "4.json").exists(), "refused before rendering anything"
    del meta["settings"]  # a cache rendered before the settings were recorded: its frame count is checked
    (cache / "3.json").write_text(json.dumps(meta))
    assert "num_frames 3 (asked 4)" in error_of(["render", str(cache), "--seeds", "3:4", "--frames", "4"], capsys)
    assert main(["render", str(cache), "--seeds", "3:4", "--frames", "3"]) == 0
    assert error_of(["render", str(cache / "3.json")], capsys).endswith("is a file, not a cache folder")


def test_sheet_checks_its_output_file(tmp_path, capsys, monkeypatch):
    enhancer = _checkpoint(tmp_path / "enh.pt", "enhancer")
    photos = tmp_path / "photos"
    photos.mkdir()
    cv2.imwrite(str(photos / "a.png"), np.full((48, 64, 3), 30, np.uint8))
    sheet = ["sheet", str(enhancer), str(photos), "--count", "1", "--out"]
    assert "not an image file name OpenCV can write" in error_of([*sheet, str(tmp_path / "sheet")], capsys)
    assert "not an image file name OpenCV can write" in error_of([*sheet, str(photos)], capsys)
    assert main([*sheet, str(tmp_path / "new" / "sheet.png")]) == 0
    assert cv2.imread(str(tmp_path / "new" / "sheet.png")) is not None, "the folder is made"
    monkeypatch.setattr(cv2, "imwrite", lambda *a: False)
    assert "OpenCV could not write it" in error_of([*sheet, str(tmp_path / "other.png")], capsys)


def test_a_teacher_that_is_not_our_checkpoint_is_named_as_such(tmp_path):
    foreign = tmp_path / "nanotrackv3.pth"
    torch.save({"args": argparse.Namespace(arch="nanotrack")}, foreign)  # not loadable weights-only, as upstream's
    with pytest.raises(CheckpointError) as err:
        OutputDistillation(foreign, torch.device("cpu"))
    assert str(err.value) == (f"--teacher {foreign}: not a mambatrack_ros checkpoint; it takes a tracker "
                              "checkpoint such as the shipped tiny.pt")


def test_two_validation_sets_of_one_folder_name_are_refused_before_the_data_loads(tmp_path, capsys):
    """Their scores would be filed under one name in the history and best.pt chosen on a mix of both."""
    a, b = (_write_sequence(tmp_path / side / "seq", moving_box_clip()) for side in ("a", "b"))
    err = error_of(["tracker", "--out", str(tmp_path / "run"), "--data", f"seq={a}", "--val", str(a),
                    "--val", str(b)], capsys)
    assert "mambatrack-train: error: tracker: two validation sets share a folder name" in err
    assert not (tmp_path / "run").exists()
