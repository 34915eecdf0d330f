"""Scoring result folders, attribute conventions, Markdown and PNG reports."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from mambatrack_ros.datasets.sequences import DARK_ATTRIBUTES, Sequence
from mambatrack_ros.evaluation.metrics import ope_scores
from mambatrack_ros.evaluation.report import (
    attribute_names,
    attribute_scores,
    evaluate_folder,
    markdown_report,
    write_report,
)

GT = np.array([[10.0, 10.0, 20.0, 20.0]] * 4)


def _seq(name: str, atts: dict[str, bool], tmp: Path) -> Sequence:
    return Sequence(name=name, frames=tuple(tmp / f"{i}.jpg" for i in range(4)), gt=GT, attributes=atts,
                    dataset="UAVDark70")


def _write(folder: Path, name: str, boxes: np.ndarray) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    np.savetxt(folder / f"{name}.txt", boxes, fmt="%.3f", delimiter=",")


@pytest.fixture
def sequences(tmp_path: Path) -> list[Sequence]:
    return [_seq("a", {"Fast_motion": True, "Occlusion": False}, tmp_path),
            _seq("b", {"Fast_motion": False, "Occlusion": True}, tmp_path),
            _seq("c", {"Fast_motion": True, "Occlusion": False}, tmp_path)]


def test_attribute_selected_and_mmot_conventions(sequences: list[Sequence]) -> None:
    per_seq = {"a": ope_scores(GT, GT), "b": ope_scores(GT + [100, 0, 0, 0], GT, force_first=False),
               "c": ope_scores(GT + [100, 0, 0, 0], GT, force_first=False)}
    assert attribute_names(sequences) == ["Fast_motion", "Occlusion"]  # UAVDark70 column order
    selected, mmot = attribute_scores(per_seq, sequences)
    assert selected["Fast_motion"].precision == pytest.approx(0.5)  # a (1.0) and c (0.0)
    assert selected["Occlusion"].precision == 0.0 and selected["Occlusion"].num_sequences == 1
    assert mmot["Fast_motion"].precision == pytest.approx(1 / 3)  # zero row for b


def test_evaluate_folder_reads_tab_results_and_names_missing(sequences: list[Sequence], tmp_path: Path) -> None:
    folder = tmp_path / "SiamX"
    _write(folder, "a", GT)
    _write(folder, "b", GT + [100, 0, 0, 0])
    np.savetxt(folder / "c.txt", GT, fmt="%.1f", delimiter="\t")
    ev = evaluate_folder("SiamX", folder, sequences)
    assert ev.overall.precision == pytest.approx((1 + 0.25 + 1) / 3)
    assert set(ev.attributes) == {"Fast_motion", "Occlusion"} and np.isnan(ev.fps)
    (folder / "c.txt").unlink()
    with pytest.raises(FileNotFoundError, match="no results for 1 sequence.*c.txt"):
        evaluate_folder("SiamX", folder, sequences)
    _write(folder, "c", GT[:2])
    with pytest.raises(ValueError, match="2 boxes but the sequence has 4 frames"):
        evaluate_folder("SiamX", folder, sequences)
    _write(folder, "c", np.vstack([GT, GT]))
    with pytest.raises(ValueError, match="8 boxes but the sequence has 4 frames"):
        evaluate_folder("SiamX", folder, sequences)
    assert evaluate_folder("SiamX", folder, sequences, max_frames=2).overall.num_frames == 6


def test_report_writes_markdown_json_and_valid_pngs(sequences: list[Sequence], tmp_path: Path) -> None:
    evals = []
    for name, shift in (("Good", 1.0), ("Bad", 15.0)):
        folder = tmp_path / name
        for s in sequences:
            _write(folder, s.name, GT + [shift, 0, 0, 0])
        evals.append(evaluate_folder(name, folder, sequences))
    written = write_report(tmp_path / "report", "UAVDark70", evals)
    md = (tmp_path / "report" / "report.md").read_text()
    assert md.index("| Good |") < md.index("| Bad |")  # ranked by AUC
    assert "NP (MMOT, mean 0–0.5)" in md and "NP@0.20 (pysot)" in md and "MMOT convention" in md
    assert "Fast motion (2)" in md
    pngs = [p for p in written if p.suffix == ".png"]
    assert len(pngs) == 3 + 3 * 2  # overall + two attributes, three plots each
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = cv2.imread(str(png))
        assert img is not None and img.shape == (600, 800, 3) and img.std() > 10
    short = markdown_report("x", evals, per_sequence=False)
    assert "Per sequence" not in short and "Per sequence" in md


def test_attribute_order_uses_dataset_scheme(tmp_path: Path) -> None:
    seq = _seq("a", {"Illumination_variation": True, "Viewpoint_change": False}, tmp_path)
    assert attribute_names([seq]) == [a for a in DARK_ATTRIBUTES if a in seq.attributes]
