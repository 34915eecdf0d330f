"""Running trackers: specs, result files, resume, parallel jobs, darkened protocol, the CLI end to end."""
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mambatrack_ros.datasets.sequences import load_dataset
from mambatrack_ros.evaluation import cli
from mambatrack_ros.evaluation.runner import RunOptions, jittered_start, result_path, run_tracker, sequence_seed
from mambatrack_ros.evaluation.trackers import check_available, parse_tracker_spec

NANO_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "models" / "nanotrack_v2"


def _moving_square(root: Path, name: str, n: int = 6) -> None:
    """A textured background and a bright square moving 3 px per frame: easy for MIL."""
    rng = np.random.default_rng(len(name))
    background = rng.integers(0, 90, (90, 120, 3), dtype=np.uint8)
    (root / name / "img").mkdir(parents=True)
    rows = []
    for i in range(n):
        frame = background.copy()
        x, y = 30 + 3 * i, 30 + i
        frame[y:y + 20, x:x + 20] = (40, 200, 240)
        frame[y + 5:y + 15, x + 5:x + 15] = (250, 250, 250)
        cv2.imwrite(str(root / name / "img" / f"{i + 1:04d}.png"), frame)
        rows.append(f"{x},{y},20,20")
    (root / name / "groundtruth_rect.txt").write_text("\n".join(rows) + "\n")


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    root = tmp_path / "squares"
    for name in ("s1", "s2"):
        _moving_square(root, name)
    return root


def test_tracker_specs_parse_and_name() -> None:
    ours = parse_tracker_spec("mambatrack:tiny,enhance=never,device=cpu")
    assert (ours.kind, ours.target, ours.enhance, ours.device) == ("mambatrack", "tiny", "never", "cpu")
    assert ours.name == "MambaTrack-tiny-enh_never"
    assert parse_tracker_spec("ours:/x/y/paper_v2.pt,language=off").name == "MambaTrack-paper_v2-nolang"
    assert parse_tracker_spec("mil").name == "MIL"
    ext = parse_tracker_spec("results:/data/SiamAPN,name=SiamAPN++")
    assert ext.name == "SiamAPN++" and not ext.runs
    with pytest.raises(ValueError, match="unknown tracker 'siamfc'"):
        parse_tracker_spec("siamfc")
    with pytest.raises(ValueError, match="enhance must be one of"):
        parse_tracker_spec("mambatrack,enhance=maybe")
    with pytest.raises(ValueError, match="bad option 'fast'"):
        parse_tracker_spec("mil,fast")
    with pytest.raises(FileNotFoundError, match="NanoTrack folder"):
        check_available(parse_tracker_spec("nano:/nonexistent"))


@pytest.mark.parametrize("kind, env", [("nano", "NANOTRACK_DIR"), ("nano3", "NANOTRACK3_DIR")])
def test_a_nanotrack_spec_without_a_folder_names_its_variable(kind: str, env: str, monkeypatch, tmp_path) -> None:
    monkeypatch.delenv(env, raising=False)
    monkeypatch.chdir(tmp_path)  # not the current folder, whatever it holds
    with pytest.raises(FileNotFoundError, match=f"no NanoTrack folder given and {env} unset: pass {kind}:DIR"):
        check_available(parse_tracker_spec(kind))


def test_mil_starts_on_a_target_of_a_few_pixels() -> None:
    """OpenCV's MIL never returned from init on a 4x4 box; run in a child so that a hang fails, not blocks."""
    code = ("import numpy as np\n"
            "from mambatrack_ros.evaluation.trackers import OpenCVTracker, parse_tracker_spec\n"
            "frame = (np.random.default_rng(0).random((120, 160, 3)) * 255).astype(np.uint8)\n"
            "mil = OpenCVTracker(parse_tracker_spec('mil'))\n"
            "mil.initialize(frame, (60.0, 40.0, 3.0, 2.0))\n"
            "print(mil.update(frame))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.startswith("("), done.stderr[-2000:]


def test_contrib_trackers_need_contrib() -> None:
    if hasattr(cv2, "TrackerCSRT") or hasattr(getattr(cv2, "legacy", None), "TrackerCSRT"):
        check_available(parse_tracker_spec("csrt"))
    else:
        with pytest.raises(RuntimeError, match="opencv-contrib-python"):
            check_available(parse_tracker_spec("csrt"))


def test_run_writes_results_and_resumes(dataset: Path, tmp_path: Path) -> None:
    seqs = load_dataset(dataset)
    spec = parse_tracker_spec("mil")
    out = tmp_path / "results"
    assert run_tracker(spec, seqs, out, progress=False) == ["s1", "s2"]
    boxes = np.loadtxt(result_path(out, "MIL", "s1"), delimiter=",")
    assert boxes.shape == (6, 4)
    np.testing.assert_array_equal(boxes[0], seqs[0].gt[0])
    assert np.abs(boxes[-1, :2] - seqs[0].gt[-1, :2]).max() < 8  # MIL follows the square
    assert (out / "MIL" / "times" / "s1_time.txt").is_file()
    assert run_tracker(spec, seqs, out, progress=False) == []  # all done: resumes to nothing
    result_path(out, "MIL", "s2").unlink()
    assert run_tracker(spec, seqs, out, progress=False) == ["s2"]
    # A prefix run is its own result set: six rows do not satisfy a 3-frame run's check, and vice versa.
    short = tmp_path / "short"
    assert run_tracker(spec, seqs, short, RunOptions(max_frames=3), progress=False) == ["s1", "s2"]
    assert len(np.loadtxt(result_path(short, "MIL", "s1"), delimiter=",")) == 3


def test_parallel_jobs_match_serial_and_darkening_is_seeded(dataset: Path, tmp_path: Path) -> None:
    seqs = load_dataset(dataset)
    spec = parse_tracker_spec("mil")
    dark = RunOptions(darken_seed=5)
    run_tracker(spec, seqs, tmp_path / "serial", dark, jobs=1, progress=False)
    run_tracker(spec, seqs, tmp_path / "pool", dark, jobs=2, progress=False)
    for s in ("s1", "s2"):
        assert result_path(tmp_path / "serial", "MIL", s).read_text() == \
            result_path(tmp_path / "pool", "MIL", s).read_text()
    assert sequence_seed(5, "s1") == sequence_seed(5, "s1") != sequence_seed(6, "s1")


def test_cli_end_to_end_on_fixture(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "eval"
    assert cli.main(["--dataset", str(dataset), "--tracker", "mil", "--protocol", "both", "--out", str(out),
                     "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "## squares\n" in printed and "## squares (darkened, seed 0)" in printed and "| MIL |" in printed
    for tag in ("squares", "squares-dark0"):
        assert (out / "report" / tag / "success.png").is_file()
        assert (out / "report" / tag / "report.md").is_file()
    # Result files of another tracker are scored without running anything.
    assert cli.main(["--dataset", str(dataset), "--tracker", f"results:{out / 'results' / 'squares' / 'MIL'},"
                     "name=Copy", "--out", str(tmp_path / "ext"), "--no-progress"]) == 0
    assert "| Copy |" in capsys.readouterr().out


def test_several_darken_seeds_are_pooled_into_their_mean(dataset: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "eval"
    assert cli.main(["--dataset", str(dataset), "--tracker", "mil", "--protocol", "darkened", "--darken-seed", "3,4",
                     "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "## squares (darkened, seed 3)" in printed and "## squares (darkened, pooled over seeds 3, 4)" in printed
    scores = {tag: json.loads((out / "report" / tag / "scores.json").read_text())["MIL"]
              for tag in ("squares-dark3", "squares-dark4", "squares-dark3+4")}
    pooled = scores["squares-dark3+4"]
    assert pooled["overall"]["num_sequences"] == 4
    assert pooled["overall"]["auc"] == pytest.approx(
        (scores["squares-dark3"]["overall"]["auc"] + scores["squares-dark4"]["overall"]["auc"]) / 2)
    assert pooled["per_sequence"]["s1 (seed 4)"] == scores["squares-dark4"]["per_sequence"]["s1"]
    # the two darkenings differ, so the pooled figure is not one seed's twice
    assert result_path(out / "results" / "squares-dark3", "MIL", "s1").read_text() != \
        result_path(out / "results" / "squares-dark4", "MIL", "s1").read_text()
    with pytest.raises(SystemExit):  # argparse's usage error, exit status 2
        cli.main(["--dataset", str(dataset), "--tracker", "mil", "--darken-seed", "1,1", "--out", str(out)])
    assert "a seed is given twice" in capsys.readouterr().err


def test_jittered_starts_move_up_to_a_pixel_and_are_pooled(dataset: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    box = (30.0, 30.0, 20.0, 20.0)
    moved = [jittered_start(box, seed) for seed in (1, 2)]
    assert moved[0] == jittered_start(box, 1) != moved[1]  # seeded, and another seed moves it elsewhere
    for start in moved:
        assert start != box and max(abs(a - b) for a, b in zip(start, box)) <= 1.0
    out = tmp_path / "eval"
    assert cli.main(["--dataset", str(dataset), "--tracker", "mil", "--protocol", "both", "--start-jitter", "1,2",
                     "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "## squares (start jittered, pooled over seeds 1, 2)" in printed
    assert "## squares (darkened, seed 0; start jittered, seed 1)" in printed
    scores = {tag: json.loads((out / "report" / tag / "scores.json").read_text())["MIL"]
              for tag in ("squares-jit1", "squares-jit2", "squares-jit1+2", "squares-dark0-jit1+2")}
    assert scores["squares-jit1+2"]["overall"]["num_sequences"] == 4
    assert scores["squares-jit1+2"]["overall"]["auc"] == pytest.approx(
        (scores["squares-jit1"]["overall"]["auc"] + scores["squares-jit2"]["overall"]["auc"]) / 2)
    # the runs started from other boxes (MIL's later boxes follow its start), while frame 0 is scored as given
    runs = [np.loadtxt(result_path(out / "results" / tag, "MIL", "s1"), delimiter=",")
            for tag in ("squares-jit1", "squares-jit2")]
    assert not np.array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0][0], runs[1][0])


def test_cli_errors_are_one_line(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["--dataset", str(tmp_path / "nope"), "--tracker", "mil", "--out", str(tmp_path)]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert cli.main(["--dataset", str(dataset), "--tracker", "mil", "--sequences", "zz", "--out",
                     str(tmp_path)]) == 2
    assert "unknown ['zz']" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse's own exit, with the spec parser's words rather than its own
        cli.main(["--dataset", str(dataset), "--tracker", "mambatrack:tiny,enhance=sometimes"])
    assert "enhance must be one of auto, always, never, got 'sometimes'" in capsys.readouterr().err


def test_a_missing_or_foreign_checkpoint_is_refused_before_any_tracker_runs(dataset: Path, tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture) -> None:
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": {}}, foreign)
    for checkpoint, reason in (("paper", "no shipped weights named 'paper' (shipped: tiny;"),
                               (str(foreign), "not a mambatrack_ros checkpoint")):
        out = tmp_path / f"out_{len(reason)}"
        assert cli.main(["--dataset", str(dataset), "--tracker", "mil", "--tracker", f"mambatrack:{checkpoint}",
                         "--out", str(out)]) == 2
        assert reason in capsys.readouterr().err
        assert not out.exists(), "MIL, listed first, did not run"


@pytest.mark.skipif(not NANO_DIR.is_dir(), reason="NanoTrack ONNX files not in ../shared/data")
def test_end_to_end_shared_tracking_with_nanotrack(shared_data: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "eval"
    rc = cli.main(["--dataset", str(shared_data / "tracking"), "--tracker", f"nano:{NANO_DIR}",
                   "--sequences", "otb_Crossing,uav123_10fps_wakeboard7", "--max-frames", "12",
                   "--out", str(out), "--no-progress"])
    assert rc == 0
    assert "| NanoTrack |" in capsys.readouterr().out
    boxes = np.loadtxt(out / "results" / "tracking-first12" / "NanoTrack" / "otb_Crossing.txt", delimiter=",")
    gt = load_dataset(shared_data / "tracking" / "otb_Crossing")[0].gt[:12]
    centre_err = np.linalg.norm((boxes[:, :2] + boxes[:, 2:] / 2) - (gt[:, :2] + gt[:, 2:] / 2), axis=1)
    assert centre_err.max() < 20, centre_err  # a real tracker follows the pedestrian for 12 frames
    assert os.path.getsize(out / "report" / "tracking-first12" / "precision.png") > 1000


def test_resume_refuses_results_of_other_weights(dataset: Path, tmp_path: Path) -> None:
    seqs = load_dataset(dataset)[:1]
    out = tmp_path / "results"
    run_tracker(parse_tracker_spec("mil"), seqs, out, RunOptions(max_frames=2), progress=False)
    run_json = out / "MIL" / "run.json"
    assert '"kind": "mil"' in run_json.read_text()
    run_json.write_text(run_json.read_text().replace('"opencv": "', '"opencv": "0.0-'))
    with pytest.raises(ValueError, match="holds results of a different MIL \\(differs in opencv\\)"):
        run_tracker(parse_tracker_spec("mil"), seqs, out, RunOptions(max_frames=2), progress=False)


def test_resume_refuses_a_result_of_another_sequence_of_the_same_name(dataset: Path, tmp_path: Path) -> None:
    """Two datasets in folders of one name (or one made again) share result paths: the old boxes must not be
    scored against the new ground truth."""
    out = tmp_path / "results"
    run_tracker(parse_tracker_spec("mil"), load_dataset(dataset)[:1], out, RunOptions(max_frames=4), progress=False)
    assert run_tracker(parse_tracker_spec("mil"), load_dataset(dataset)[:1], out, RunOptions(max_frames=4),
                       progress=False) == [], "the same sequence resumes"
    other = tmp_path / "elsewhere" / dataset.name
    _moving_square(other, "s1", n=7)  # same name, one frame more and other ground truth
    with pytest.raises(ValueError, match="s1.txt was tracked on another s1"):
        run_tracker(parse_tracker_spec("mil"), load_dataset(other)[:1], out, RunOptions(max_frames=4),
                    progress=False)


def test_the_runtime_a_spec_resolves_to_is_part_of_its_fingerprint() -> None:
    from mambatrack_ros.evaluation.trackers import fingerprint

    default = fingerprint(parse_tracker_spec("mambatrack:tiny"))
    torch_run = fingerprint(parse_tracker_spec("mambatrack:tiny,runtime=torch"))
    assert "runs_on" not in default, "the default key is what runs made before it had"
    assert torch_run["runs_on"] == "cpu/torch" and default == {k: v for k, v in torch_run.items() if k != "runs_on"}
    assert fingerprint(parse_tracker_spec("mambatrack:tiny,device=cpu")) == default


def test_fingerprint_follows_the_checkpoint_bytes(tmp_path: Path) -> None:
    from mambatrack_ros.evaluation.trackers import fingerprint

    ckpt = tmp_path / "mine.pt"
    ckpt.write_bytes(b"weights v1")
    spec = parse_tracker_spec(f"mambatrack:{ckpt},enhance=never")
    first = fingerprint(spec)
    assert first["enhance"] == "never" and len(first["checkpoint_sha256"]) == 64
    ckpt.write_bytes(b"weights v2")
    assert fingerprint(spec)["checkpoint_sha256"] != first["checkpoint_sha256"]
    with pytest.raises(FileNotFoundError, match="checkpoint .*nope.pt.* not found"):
        fingerprint(parse_tracker_spec(f"mambatrack:{tmp_path / 'nope.pt'}"))


def test_redetect_spec_sets_the_tracker_options_and_names_the_run(tmp_path: Path) -> None:
    from mambatrack_ros.evaluation.trackers import MambaTrackRunner, fingerprint

    spec = parse_tracker_spec("mambatrack:tiny,redetect_windows=3,redetect_threshold=0.6,"
                              "redetect_confirm_frames=2,device=cpu")
    assert spec.name == ("MambaTrack-tiny-redetect_windows_3-redetect_threshold_0.6-redetect_confirm_frames_2")
    assert fingerprint(spec)["redetect"] == "3:0.6:2:crops=2"
    assert fingerprint(parse_tracker_spec("mambatrack:tiny,redetect_windows=0"))["redetect"] == "0:0.5:1", \
        "with re-detection off its later options do not act, and the key is what it was before them"
    config = MambaTrackRunner(spec)._tracker.config
    assert (config.redetect_windows, config.redetect_threshold, config.redetect_confirm_frames) == (3, 0.6, 2)
    assert fingerprint(parse_tracker_spec("mambatrack:tiny"))["redetect"] == "2:0.5:1:crops=2", "the defaults"
    assert fingerprint(parse_tracker_spec("mambatrack:tiny,redetect_interval=4"))["redetect"] == "2:0.5:1:4:crops=2"
    assert fingerprint(parse_tracker_spec("mambatrack:tiny,redetect_crops=0"))["redetect"] == "2:0.5:1", \
        "no budget: the key of the runs made before the option"
    with pytest.raises(ValueError, match="redetect_windows must be an integer"):
        parse_tracker_spec("mambatrack,redetect_windows=two")
    with pytest.raises(ValueError, match="redetect_threshold must be a number in"):
        parse_tracker_spec("mambatrack,redetect_threshold=1.5")


def test_progress_lines_when_not_a_terminal() -> None:
    import io

    from mambatrack_ros.evaluation.runner import Progress

    stream = io.StringIO()
    bar = Progress("MIL", total_frames=10, total_seqs=2, stream=stream)
    bar.frame(5)
    assert stream.getvalue() == ""  # no line per frame in a log
    bar.sequence("boat1")
    line = stream.getvalue()
    assert line.startswith("[MIL] |###############...............| 1/2 seq 5/10 fr") and line.endswith("boat1\n")
