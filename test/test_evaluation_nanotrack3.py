"""NanoTrack v3 peer (``nano3``): spec, files and package errors, upstream crops, real features, a real sequence."""
import sys
from pathlib import Path

import numpy as np
import pytest

from mambatrack_ros.datasets.sequences import load_sequence
from mambatrack_ros.evaluation import cli
from mambatrack_ros.evaluation.metrics import ope_scores
from mambatrack_ros.evaluation.nanotrack3 import NanoTrack3, NanoTrackConfig, subwindow
from mambatrack_ros.evaluation.trackers import check_available, nanotrack3_files, parse_tracker_spec

NANO3_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "models" / "nanotrack_v3"
CONFIG = "TRACK:\n    EXEMPLAR_SIZE: 127\n    INSTANCE_SIZE: 255\n    PENALTY_K: 0.2\nPOINT:\n    STRIDE: 16\n"


@pytest.fixture(scope="module")
def nano3_dir() -> Path:
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    if not NANO3_DIR.is_dir():
        pytest.skip(f"NanoTrack v3 files not found at {NANO3_DIR}")
    return NANO3_DIR


def _fake_folder(root: Path, with_config: bool = True) -> Path:
    root.mkdir()
    (root / "nanotrack_backbone.onnx").write_bytes(b"")
    (root / "nanotrack_head.onnx").write_bytes(b"")
    if with_config:
        (root / "configv3.yaml").write_text(CONFIG)
    return root


def test_spec_parses_with_the_env_default(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = parse_tracker_spec("nano3:/models/v3,name=NT3")
    assert (spec.kind, spec.target, spec.name) == ("nano3", "/models/v3", "NT3")
    monkeypatch.setenv("NANOTRACK3_DIR", "/from/env")
    spec = parse_tracker_spec("nano3")
    assert (spec.target, spec.name) == ("/from/env", "NanoTrack-v3")
    assert parse_tracker_spec("nano").target != "/from/env"  # v2 keeps its own variable
    with pytest.raises(ValueError, match=r"nano3\[:DIR\]"):
        parse_tracker_spec("nano4")


def test_missing_folder_file_and_package_are_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(FileNotFoundError, match="NanoTrack folder .* pass nano3:DIR or set NANOTRACK3_DIR"):
        check_available(parse_tracker_spec(f"nano3:{tmp_path / 'nope'}"))
    no_config = _fake_folder(tmp_path / "no_config", with_config=False)
    with pytest.raises(FileNotFoundError, match=r"expected config\*\.yaml"):
        check_available(parse_tracker_spec(f"nano3:{no_config}"))
    (no_config / "nanotrack_head.onnx").unlink()
    with pytest.raises(FileNotFoundError, match=r"expected \*backbone\*.onnx and \*head\*.onnx \(NanoTrack v3\)"):
        check_available(parse_tracker_spec(f"nano3:{no_config}"))
    folder = _fake_folder(tmp_path / "complete")
    assert NanoTrackConfig.from_yaml(nanotrack3_files(folder)[2]) == NanoTrackConfig(penalty_k=0.2)
    bad = tmp_path / "bad.yaml"
    for text, message in (("TRACK: [1, 2\n", "not valid YAML"), ("POINT:\n    STRIDE: 16\n", "no TRACK section"),
                          ("TRACK:\n    LR: fast\n", "lr must be float, got 'fast'")):
        bad.write_text(text)
        with pytest.raises(ValueError, match=message):
            NanoTrackConfig.from_yaml(bad)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # as if the package were not installed
    with pytest.raises(RuntimeError, match="needs the onnxruntime and onnx pip packages"):
        check_available(parse_tracker_spec(f"nano3:{folder}"))


def test_subwindow_rounds_and_pads_like_upstream() -> None:
    frame = np.arange(20 * 30 * 3, dtype=np.uint8).reshape(20, 30, 3)
    fill = np.array([10.7, 20.2, 30.9])
    inside = subwindow(frame, np.array([10.0, 8.0]), 7, 7, fill)
    np.testing.assert_array_equal(inside, frame[4:11, 6:13])  # floor(8 - 4 + 0.5) = 4, floor(10 - 4 + 0.5) = 6
    corner = subwindow(frame, np.array([1.0, 0.0]), 7, 7, fill)
    np.testing.assert_array_equal(corner[4:, 3:], frame[0:3, 0:4])
    np.testing.assert_array_equal(corner[:4, 0], np.tile([10, 20, 30], (4, 1)))  # the mean colour, truncated
    np.testing.assert_array_equal(corner[5, :3], np.tile([10, 20, 30], (3, 1)))
    assert subwindow(frame, np.array([15.0, 10.0]), 5, 11, fill).shape == (5, 5, 3)


def test_features_of_template_and_search_crops(nano3_dir: Path) -> None:
    import onnxruntime as ort

    backbone, head, config = nanotrack3_files(nano3_dir)
    tracker = NanoTrack3(backbone, head, NanoTrackConfig.from_yaml(config), threads=1)
    rng = np.random.default_rng(0)
    assert tracker.features(rng.integers(0, 256, (127, 127, 3), dtype=np.uint8)).shape == (1, 96, 8, 8)
    search = rng.integers(0, 256, (255, 255, 3), dtype=np.uint8)
    feats = tracker.features(search)
    assert feats.shape == (1, 96, 16, 16)
    # Only the input's declared shape was edited: at 255 the graph gives what the file as shipped gives.
    original = ort.InferenceSession(str(backbone), providers=["CPUExecutionProvider"])
    blob = np.ascontiguousarray(search[:, :, ::-1].transpose(2, 0, 1)[None], dtype=np.float32)
    np.testing.assert_allclose(feats, original.run(None, {"input": blob})[0], rtol=1e-5, atol=1e-4)


def test_tracks_a_real_sequence_far_better_than_standing_still(nano3_dir: Path, shared_data: Path,
                                                               tmp_path: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    name, frames = "uav123_10fps_wakeboard7", 40
    out = tmp_path / "eval"
    assert cli.main(["--dataset", str(shared_data / "tracking"), "--tracker", f"nano3:{nano3_dir}",
                     "--sequences", name, "--max-frames", str(frames), "--out", str(out), "--no-progress"]) == 0
    assert "| NanoTrack-v3 |" in capsys.readouterr().out
    gt = load_sequence(shared_data / "tracking" / name).gt[:frames]
    pred = np.loadtxt(out / "results" / f"tracking-first{frames}" / "NanoTrack-v3" / f"{name}.txt", delimiter=",")
    tracked = ope_scores(pred, gt).auc
    still = ope_scores(np.tile(gt[0], (frames, 1)), gt).auc
    assert tracked > still + 0.3 and tracked > 0.6, (tracked, still)
