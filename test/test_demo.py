"""The demo's parts that need no live node: the cached demo bag, the summary, the contact sheet and video."""
import json

import numpy as np
import pytest

from mambatrack_ros.bag import topics as T
from mambatrack_ros.bag.io import BagError, BagReader
from mambatrack_ros.demo.contact_sheet import SheetFrame, box_iou, contact_sheet, write_video
from mambatrack_ros.demo.demo import STAMP_FILE, demo_bag, demo_checkpoint, summary_lines
from mambatrack_ros.synthetic.night_flight import NightFlightConfig

TINY = NightFlightConfig(width=96, height=64, num_frames=3, fps=10.0)


def test_demo_bag_is_built_once_and_reused(tmp_path):
    bag, reused = demo_bag(tmp_path / "flight", TINY, seed=1)
    assert not reused and json.loads((tmp_path / "flight" / STAMP_FILE).read_text())["seed"] == 1
    with BagReader(bag) as r:
        assert r.counts[T.IMAGE] == 3 and r.counts[T.GROUNDTRUTH] == 3
    mtime = next(bag.iterdir()).stat().st_mtime_ns
    assert demo_bag(tmp_path / "flight", TINY, seed=1) == (bag, True)
    assert next(bag.iterdir()).stat().st_mtime_ns == mtime
    _, reused = demo_bag(tmp_path / "flight", TINY, seed=2)  # other settings: rebuilt
    assert not reused
    (tmp_path / "mine").mkdir()
    with pytest.raises(BagError, match="not made by mambatrack-demo"):
        demo_bag(tmp_path / "mine", TINY, seed=1)


def _items(n: int = 5) -> list[SheetFrame]:
    frame = np.full((64, 96, 3), 20, np.uint8)
    return [SheetFrame(i, frame, (10.0 + i, 10.0, 20.0, 16.0), None if i == 3 else (12.0 + i, 10.0, 20.0, 16.0),
                       0.5, np.full((32, 32, 3), 200, np.uint8) if i else None, processed=i != 2)
            for i in range(n)]


def test_contact_sheet_and_video(tmp_path):
    items = _items()
    assert box_iou(items[0].box, items[0].truth) == pytest.approx(18 * 16 / (2 * 320 - 18 * 16))
    assert box_iou(None, items[0].truth) == 0.0
    sheet = contact_sheet(items, 10.0, ["title", "second line"], tiles=4, columns=2, occluded=[0, 1, 0, 0, 0])
    assert sheet.dtype == np.uint8 and sheet.ndim == 3 and sheet.shape[1] > 2 * 360
    assert (sheet == (255, 60, 200)).all(axis=2).any(), "the tracker's box is drawn"
    video = write_video(tmp_path / "a.mp4", items, 10.0, width=96)
    assert video.stat().st_size > 0


def test_summary_reports_weights_and_figures():
    figures = {"frames_in_bag": 10, "frames_published": 10, "frames_processed": 7, "frames_dropped": 3,
               "frames_with_a_box": 6, "processing_rate_hz": 3.5,
               "latency_ms": {"mean": 120.0, "p50": 110.0, "p95": 200.0, "max": 250.0},
               "scores": {"auc": 0.5, "precision": 0.6, "norm_precision": 0.55}}
    text = "\n".join(summary_lines(figures, "x.pt", 10.0, 1.0, "a car", 12.0))
    assert "weights: x.pt" in text and "7/10 frames" in text and "p95 200 ms" in text and "AUC 0.500" in text


def test_a_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(BagError, match="not found at"):
        demo_checkpoint(str(tmp_path / "absent.pt"))
    assert demo_checkpoint("tiny") == "tiny"  # the committed default weights


def test_demo_finds_the_dds_profile_in_an_install_else_the_source_tree(tmp_path, monkeypatch):
    from mambatrack_ros.ros_env import PACKAGE_ROOT, installed_file

    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    assert installed_file("params/fastdds.xml") == PACKAGE_ROOT / "params" / "fastdds.xml"
    (tmp_path / "share/ament_index/resource_index/packages").mkdir(parents=True)  # an install prefix's layout
    (tmp_path / "share/ament_index/resource_index/packages/mambatrack_ros").touch()
    (tmp_path / "share/mambatrack_ros/params").mkdir(parents=True)
    (tmp_path / "share/mambatrack_ros/params/fastdds.xml").write_text("<dds/>")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path))
    assert installed_file("params/fastdds.xml") == tmp_path / "share/mambatrack_ros/params/fastdds.xml"
    assert installed_file("params/no_such.xml") is None


def test_demo_mistakes_are_one_line_before_anything_runs(tmp_path, capsys):
    from mambatrack_ros.demo.demo import main

    with pytest.raises(SystemExit):  # one frame is the start box alone: a perfect score by construction
        main(["--frames", "1", "--out", str(tmp_path / "d")])
    assert "argument --frames: expected at least 2 frames" in capsys.readouterr().err
    taken = tmp_path / "a_file"
    taken.write_text("")
    assert main(["--out", str(taken)]) == 1
    assert capsys.readouterr().err.strip().startswith("mambatrack-demo: error: [Errno 17] File exists")
