"""Dataset loaders on small fixture folders in every supported layout."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from mambatrack_ros.datasets.sequences import (
    DARK_ATTRIBUTES,
    NAT_ATTRIBUTES,
    LayoutError,
    detect_layout,
    load_dataset,
    load_sequence,
    read_boxes,
)

BOXES = [[1, 2, 3, 4], [2, 3, 3, 4], [3.5, 4, 3, 4]]


def _frames(folder: Path, n: int = 3, digits: int = 5) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img = np.full((8, 10, 3), (10 * i, 100, 200), np.uint8)  # BGR on disk
        cv2.imwrite(str(folder / f"{i + 1:0{digits}d}.jpg"), img)


def _boxes(path: Path, sep: str = ",", eol: str = "\n", rows=BOXES) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes("".join(sep.join(str(v) for v in r) + eol for r in rows).encode())


def test_dark_layout_with_attributes(tmp_path: Path) -> None:
    root = tmp_path / "UAVDark135"
    for name in ("car1", "bike2"):
        _frames(root / "data_seq" / name)
        _boxes(root / "anno" / f"{name}.txt")
    (root / "anno" / "att").mkdir()
    (root / "anno" / "att" / "car1.txt").write_text("1,0,0,1,0\n")
    assert detect_layout(root) == "dark"
    seqs = load_dataset(root)
    assert [s.name for s in seqs] == ["bike2", "car1"]
    car = seqs[1]
    assert car.dataset == "UAVDark135" and len(car) == 3 and car.gt.shape == (3, 4)
    assert car.attributes == dict(zip(DARK_ATTRIBUTES, [True, False, False, True, False]))
    assert seqs[0].attributes == {}
    frame = car.read_frame(0)
    assert frame.shape == (8, 10, 3) and frame.dtype == np.uint8
    assert frame[0, 0, 0] > 150 and frame[0, 0, 2] < 50  # RGB, not BGR


def test_nested_nat2021_folder_and_nat_scheme(tmp_path: Path) -> None:
    root = tmp_path / "NAT2021-L"
    _frames(root / "NAT2021" / "data_seq" / "L0001")
    _boxes(root / "NAT2021" / "anno" / "L0001.txt")
    (root / "NAT2021" / "att").mkdir()
    (root / "NAT2021" / "att" / "L0001.txt").write_text(",".join(["0"] * 11 + ["1"]))
    (seq,) = load_dataset(root)
    assert seq.attributes["Viewpoint_change"] and sum(seq.attributes.values()) == 1
    assert list(seq.attributes) == list(NAT_ATTRIBUTES)


def test_mmot_layout_reads_language_and_attributes(tmp_path: Path) -> None:
    root = tmp_path / "NAT2021"
    seq_dir = root / "0001"
    _frames(seq_dir / "imgs")
    _boxes(seq_dir / "groundtruth_rect.txt")
    (seq_dir / "language.txt").write_text("the white car on the left\n")
    (seq_dir / "attributes.txt").write_text("1,0,0,0,0,0,1,0,0,0,0,0\n")
    assert detect_layout(root) == "mmot"
    (seq,) = load_dataset(root)
    assert seq.language == "the white car on the left"
    assert seq.attributes["Aspect_ratio_change"] and seq.attributes["Low_ambient_intensity"]


def test_otb_layout_with_crlf_tabs_and_fractions(tmp_path: Path) -> None:
    root = tmp_path / "mine"
    _frames(root / "a" / "img", digits=4)
    _boxes(root / "a" / "groundtruth_rect.txt", sep="\t", eol="\r\n")
    _frames(root / "b" / "img")
    _boxes(root / "b" / "groundtruth_rect.txt")
    assert detect_layout(root) == "otb"
    seqs = load_dataset(root)
    np.testing.assert_array_equal(seqs[0].gt, BOXES)
    assert seqs[1].init_box == (1.0, 2.0, 3.0, 4.0) and seqs[0].language == ""
    # A single sequence folder is a dataset of one.
    assert [s.name for s in load_dataset(root / "a")] == ["a"]


def test_got10k_split_with_absence_and_test_split_single_row(tmp_path: Path) -> None:
    root = tmp_path / "val"
    for name in ("GOT-10k_Val_000002", "GOT-10k_Val_000001"):
        _frames(root / name, digits=8)
        _boxes(root / name / "groundtruth.txt")
        (root / name / "absence.label").write_text("0\n1\n0\n")
    (root / "list.txt").write_text("GOT-10k_Val_000002\nGOT-10k_Val_000001\n")
    assert detect_layout(root) == "got10k"
    seqs = load_dataset(root)
    assert [s.name for s in seqs] == ["GOT-10k_Val_000002", "GOT-10k_Val_000001"]  # list.txt order
    assert np.isnan(seqs[0].gt[1]).all() and not np.isnan(seqs[0].gt[0]).any()
    test_seq = tmp_path / "test" / "GOT-10k_Test_000001"
    _frames(test_seq, digits=8)
    _boxes(test_seq / "groundtruth.txt", rows=BOXES[:1])
    seq = load_sequence(test_seq)
    assert not seq.has_full_gt and seq.init_box == (1.0, 2.0, 3.0, 4.0)


def test_lasot_layout_with_testing_set(tmp_path: Path) -> None:
    root = tmp_path / "LaSOT"
    for name in ("airplane-1", "airplane-2"):
        _frames(root / "airplane" / name / "img", digits=8)
        _boxes(root / "airplane" / name / "groundtruth.txt")
        (root / "airplane" / name / "nlp.txt").write_text(f"plane {name}")
    assert detect_layout(root) == "lasot"
    assert len(load_dataset(root)) == 2
    (root / "testing_set.txt").write_text("airplane-2\n")
    (seq,) = load_dataset(root)
    assert seq.name == "airplane-2" and seq.language == "plane airplane-2"


def test_unknown_layout_says_what_was_expected(tmp_path: Path) -> None:
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.md").write_text("x")
    with pytest.raises(LayoutError, match="unknown dataset layout. Expected one of: data_seq"):
        load_dataset(tmp_path)


def test_frame_and_box_count_mismatch_is_an_error(tmp_path: Path) -> None:
    _frames(tmp_path / "s" / "img", n=2)
    _boxes(tmp_path / "s" / "groundtruth_rect.txt")
    with pytest.raises(LayoutError, match="2 frames but 3 ground-truth rows"):
        load_sequence(tmp_path / "s")


def test_frames_are_in_numeric_order_and_hidden_files_are_not_frames(tmp_path: Path) -> None:
    _frames(tmp_path / "s" / "img", n=12, digits=1)  # 1.jpg ... 12.jpg, as ffmpeg's %d.jpg writes them
    (tmp_path / "s" / "img" / "._1.jpg").write_bytes(b"\x00\x05\x16\x07")  # macOS AppleDouble
    _boxes(tmp_path / "s" / "groundtruth_rect.txt", rows=[[1, 2, 3, 4]] * 12)
    seq = load_sequence(tmp_path / "s")
    assert [p.name for p in seq.frames] == [f"{i}.jpg" for i in range(1, 13)]


def test_a_bad_sequence_is_skipped_with_a_warning_and_the_rest_load(tmp_path: Path, caplog) -> None:
    root = tmp_path / "OTB"
    for name in ("Basketball", "David", "Zero"):
        _frames(root / name / "img", n=3)
    _boxes(root / "Basketball" / "groundtruth_rect.txt")
    _boxes(root / "David" / "groundtruth_rect.txt", rows=BOXES[:2])  # its ground truth starts later
    _boxes(root / "Zero" / "groundtruth_rect.txt", rows=[[0, 0, 0, 0], *BOXES[1:]])  # no start box
    dark = tmp_path / "DarkTrack2021"
    _frames(dark / "data_seq" / "car1")
    _boxes(dark / "anno" / "car1.txt")
    (dark / "data_seq" / "empty").mkdir()
    _boxes(dark / "anno" / "empty.txt")
    _boxes(dark / "anno" / "bird1_1.txt")  # UAV123's split annotations: no frame folder of that name
    with caplog.at_level("WARNING"):
        assert [s.name for s in load_dataset(root)] == ["Basketball"]
        assert [s.name for s in load_dataset(dark)] == ["car1"]
    warned = " ".join(r.getMessage() for r in caplog.records)
    assert "'David': 3 frames but 2 ground-truth rows" in warned and "skipped" in warned
    assert "'Zero': the first ground-truth box 0,0,0,0 is not a start box" in warned
    assert "'empty': no frames" in warned
    assert f"{root}: 2 of 3 sequences skipped (above); the results cover the other 1" in warned
    assert "bird1_1.txt: no frame folder" in warned and f"{dark}: 2 of 3 sequences skipped" in warned
    with pytest.raises(LayoutError, match="not a start box"):  # one sequence asked for by its folder: an error
        load_dataset(root / "Zero")


def test_malformed_box_line_names_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "gt.txt"
    path.write_text("1,2,3,4\n1,2,x,4\n")
    with pytest.raises(LayoutError, match=r"gt.txt:2: expected 4 numbers"):
        read_boxes(path)
    path.write_text("1,2,3\n")
    with pytest.raises(LayoutError, match="got 3"):
        read_boxes(path)
    path.write_text("NaN,NaN,NaN,NaN\n\n4,5,6,7\n")
    assert np.isnan(read_boxes(path)[0]).all() and len(read_boxes(path)) == 2


def test_shared_tracking_folder_loads(shared_data: Path) -> None:
    seqs = load_dataset(shared_data / "tracking")
    by_name = {s.name: s for s in seqs}
    assert len(by_name["otb_Crossing"]) == 120 and by_name["otb_Crossing"].has_full_gt
    assert by_name["dtb70_Surfing06"].gt[1, 0] == 722.5


def test_stretched_copies_scale_frames_and_boxes_on_one_axis(tmp_path: Path) -> None:
    from mambatrack_ros.datasets.stretch import stretch_dataset
    from mambatrack_ros.training.cli import main as train_main

    _frames(tmp_path / "src" / "car1" / "img")
    _boxes(tmp_path / "src" / "car1" / "groundtruth_rect.txt")
    assert train_main(["stretch", str(tmp_path / "src"), str(tmp_path / "out"), "--factor", "3"]) == 0
    stretched = {seq.name: seq for seq in load_dataset(tmp_path / "out")}
    assert sorted(stretched) == ["car1_tall", "car1_wide"]
    wide, tall = stretched["car1_wide"], stretched["car1_tall"]
    assert cv2.imread(str(wide.frames[0])).shape[:2] == (8, 30)
    assert cv2.imread(str(tall.frames[0])).shape[:2] == (24, 10)
    np.testing.assert_allclose(wide.gt, np.array(BOXES) * [3, 1, 3, 1])
    np.testing.assert_allclose(tall.gt, np.array(BOXES) * [1, 3, 1, 3])
    with pytest.raises(ValueError, match="factor"):
        stretch_dataset(tmp_path / "src", tmp_path / "bad", factor=0)
    assert train_main(["stretch", str(tmp_path / "missing"), str(tmp_path / "x")]) == 2
