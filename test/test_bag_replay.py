"""Synchronous replay through the node's pipeline (random-weight tiny model: boxes are not judged, only the
plumbing, the determinism and the scoring)."""
import json
import logging
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from ros_helpers import random_checkpoint

from mambatrack_ros.bag import topics as T
from mambatrack_ros.bag.convert import convert_folder
from mambatrack_ros.bag.io import BagError, BagReader, BagWriter
from mambatrack_ros.bag.replay import STAGES, replay
from mambatrack_ros.bag.replay import main as replay_main
from mambatrack_ros.bag.tracking_bag import write_tracking_bag
from mambatrack_ros.synthetic.night_flight import NightFlightConfig, generate_sequence
from mambatrack_ros.tracking.tracker import TrackerConfig
from msg_adapters import box_to_roi, make_header, make_string, rgb_to_image, stamp_ns
from msg_adapters.detections import detections_to_tracks, make_detection

FLIGHT = generate_sequence(NightFlightConfig(width=192, height=112, num_frames=4, occlusion=False), seed=4)


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> TrackerConfig:
    ckpt = random_checkpoint(tmp_path_factory.mktemp("ckpt"))
    return TrackerConfig(checkpoint=ckpt, device="cpu", enhance_mode="never")


@pytest.fixture(scope="module")
def flight_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "flight"
    write_tracking_bag(path, FLIGHT.frames, FLIGHT.fps, prompt=FLIGHT.prompt, groundtruth=FLIGHT.boxes)
    return path


def _detections(bag) -> list:
    with BagReader(bag) as r:
        return [r.decode(m) for m in r.messages([T.DETECTIONS])]


def test_replay_is_deterministic_and_writes_inputs_and_outputs(config, flight_bag, tmp_path):
    a = replay(flight_bag, tmp_path / "a", config, want_enhanced=True, progress=False)
    b = replay(flight_bag, tmp_path / "b", config, progress=False)
    assert a.frames == b.frames == 4 and a.prompt == FLIGHT.prompt
    assert a.boxes == b.boxes, "same bag, same machine: same boxes"
    assert all(box is not None for box in a.boxes.values())
    assert a.scores is not None and a.scores.num_frames == 4 and 0 <= a.scores.auc <= 1
    with BagReader(tmp_path / "a") as r:
        assert {T.IMAGE, T.PROMPT, T.ROI, T.GROUNDTRUTH, T.DETECTIONS, T.ENHANCED} <= set(r.topics)
        assert r.counts[T.DETECTIONS] == 4 and r.counts[T.ENHANCED] >= 3
        images = {m.stamp_ns: stamp_ns(r.decode(m).header) for m in r.messages([T.IMAGE])}
        outputs = {m.stamp_ns: r.decode(m) for m in r.messages([T.DETECTIONS])}
    assert images.keys() == outputs.keys(), "each output is recorded at its image's record time"
    assert all(stamp_ns(d.header) == images[t] for t, d in outputs.items()), "headers copied from the images"
    assert [detections_to_tracks(d)[0].box for d in _detections(tmp_path / "b")] == list(b.boxes.values())
    for summary in (a, b):
        means = summary.stage_means()
        assert list(means) == list(STAGES) and all(v >= 0 for v in means.values())
        assert means["network"] > 0 and means["write"] > 0 and means["read"] > 0


def test_a_bare_mcap_file_replays_and_its_copied_topics_get_their_type_hashes(config, flight_bag, tmp_path):
    """A .mcap without its metadata.yaml (another recorder's, or one copied out of its folder) has the
    definitions but no type hashes; the output bag, a rosbag2 bag, must still carry them."""
    bare = tmp_path / "flight.mcap"
    bare.write_bytes(next(flight_bag.glob("*.mcap")).read_bytes())
    with BagReader(bare) as r:
        assert r.connection(T.PROMPT).digest == "", "a bare file carries no hashes: else this tests nothing"
    summary = replay(bare, tmp_path / "out", config, progress=False)
    assert summary.frames == 4 and summary.prompt == FLIGHT.prompt
    with BagReader(flight_bag) as original, BagReader(tmp_path / "out") as out:
        for topic in (T.IMAGE, T.PROMPT, T.ROI, T.GROUNDTRUTH):
            assert out.connection(topic).digest == original.connection(topic).digest
        assert out.counts[T.DETECTIONS] == 4


def test_truncated_image_is_rejected_with_a_warning_and_the_replay_goes_on(config, tmp_path, caplog):
    with BagWriter(tmp_path / "cut") as w:
        w.add_topic(T.IMAGE, T.IMAGE_TYPE)
        w.write(T.ROI, 1_000_000_000, box_to_roi(tuple(FLIGHT.boxes[0])))
        for i, frame in enumerate(FLIGHT.frames[:3]):
            stamp = 1_000_000_000 * (i + 1)
            raw = serialize_message(rgb_to_image(frame, make_header(stamp, "camera")))
            w.write_raw(T.IMAGE, stamp, raw[:len(raw) // 2] if i == 1 else raw)
    with caplog.at_level(logging.WARNING, logger="mambatrack_ros.bag.replay"):
        summary = replay(tmp_path / "cut", None, config, progress=False)
    assert summary.frames == 2 and summary.rejected == 1
    assert sorted(summary.boxes) == [1_000_000_000, 3_000_000_000]
    assert any("truncated" in r.getMessage() for r in caplog.records)
    assert summary.stage_means()["write"] == 0.0, "no output bag, nothing written"


def test_sqlite3_compressed_without_prompt_topic(config, tmp_path):
    src = tmp_path / "in"
    write_tracking_bag(src, FLIGHT.frames[:3], FLIGHT.fps, groundtruth=FLIGHT.boxes[:3], storage="sqlite3",
                       compressed=True)
    summary = replay(src, tmp_path / "out", config, storage="sqlite3", progress=False)
    assert summary.image_topic == T.COMPRESSED and summary.prompt == "" and summary.frames == 3
    with BagReader(tmp_path / "out") as r:
        assert r.counts[T.DETECTIONS] == 3 and T.PROMPT not in r.topics
        assert next(r.path.glob("*.db3"))


def test_cli_prompt_and_roi_override_and_summary_json(config, flight_bag, tmp_path, capsys):
    rc = replay_main([str(flight_bag), "-o", str(tmp_path / "o"), "--prompt", "", "--roi", "60,40,20,20",
                      "--max-frames", "2", "--checkpoint", config.checkpoint, "--device", "cpu",
                      "--enhance-mode", "never", "--threads", "1", "-q", "--summary-json", str(tmp_path / "s.json"),
                      "--no-images"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "replayed 2 frames" in out and "AUC" in out
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["frames"] == 2 and summary["prompt"] == "" and summary["scores"]["num_frames"] == 2
    assert list(summary["stage_ms_per_frame"]) == list(STAGES)
    with BagReader(tmp_path / "o") as r:
        assert T.IMAGE not in r.topics and r.counts[T.DETECTIONS] == 2 and T.GROUNDTRUTH in r.topics
    first = detections_to_tracks(_detections(tmp_path / "o")[0])[0]
    assert first.box == (60.0, 40.0, 20.0, 20.0), "the first frame reports the given ROI"


def test_bag_errors_before_any_model_is_loaded(tmp_path, capsys):
    bad = TrackerConfig(checkpoint=str(tmp_path / "no_such.pt"))  # never loaded: the bag is refused first
    with BagWriter(tmp_path / "p") as w:
        w.write(T.PROMPT, 1, make_string("x"))
    with pytest.raises(BagError, match="no image topic.*it has: /prompt"):
        replay(tmp_path / "p", None, bad, progress=False)
    write_tracking_bag(tmp_path / "noroi", FLIGHT.frames[:1], 10.0)
    with pytest.raises(BagError, match="no initial box.*--roi"):
        replay(tmp_path / "noroi", None, bad, progress=False)
    assert replay_main([str(tmp_path / "missing")]) == 1
    assert replay_main([str(tmp_path / "noroi"), "--threads", "-1"]) == 1
    assert "threads must be an integer >= 0" in capsys.readouterr().err


def test_real_sequence_converts_replays_and_scores(config, shared_data, tmp_path):
    folder = shared_data / "tracking" / "otb_Crossing"
    if not folder.is_dir():
        pytest.skip(f"{folder} not present")
    assert convert_folder(folder, tmp_path / "crossing", max_frames=4, prompt="the pedestrian") == 4
    summary = replay(tmp_path / "crossing", None, config, progress=False)
    gt = np.loadtxt(folder / "groundtruth_rect.txt", delimiter=",")[:4]
    assert summary.frames == 4 and summary.scores is not None and summary.scores.num_frames == 4
    assert np.allclose(list(summary.groundtruth.values()), gt)
    assert summary.boxes[min(summary.boxes)] == tuple(float(v) for v in gt[0])


def test_roi_recorded_with_its_image_applies_to_that_image(config, tmp_path):
    with BagWriter(tmp_path / "same") as w:  # the ROI is written after the image, at the same record time
        header = make_header(5_000_000_000, "camera")
        w.write(T.IMAGE, 5_000_000_000, rgb_to_image(FLIGHT.frames[0], header))
        w.write(T.ROI, 5_000_000_000, box_to_roi((50, 30, 20, 20)))
    summary = replay(tmp_path / "same", None, config, progress=False)
    assert summary.boxes == {5_000_000_000: (50.0, 30.0, 20.0, 20.0)}


def test_replays_that_track_nothing_fail_with_the_reason(config, tmp_path, capsys):
    bad = TrackerConfig(checkpoint=str(tmp_path / "no_such.pt"))
    with BagWriter(tmp_path / "empty") as w:  # topics, no messages
        w.add_topic(T.IMAGE, "sensor_msgs/msg/Image")
        w.add_topic(T.ROI, "sensor_msgs/msg/RegionOfInterest")
    with pytest.raises(BagError, match="image topic /camera/image has no messages"):
        replay(tmp_path / "empty", None, bad, progress=False)
    assert replay_main([str(tmp_path / "empty"), "--no-output", "-q"]) == 1
    assert "has no messages" in capsys.readouterr().err
    common = ["--no-output", "-q", "--checkpoint", config.checkpoint, "--device", "cpu", "--enhance-mode", "never"]
    assert replay_main([str(_flight(tmp_path)), "--roi", "5000,10,20,20",
                        *common]) == 1
    assert "nothing was tracked in 2 frames" in capsys.readouterr().err
    assert replay_main([str(_flight(tmp_path, "ok")), "--roi", "60,40,20,20", *common]) == 0


def _flight(tmp_path: Path, name: str = "two") -> Path:
    path = tmp_path / name
    write_tracking_bag(path, FLIGHT.frames[:2], FLIGHT.fps)
    return path


def test_replay_options_reach_the_tracker():
    from mambatrack_ros.bag.replay import build_parser, tracker_config_from

    args = build_parser().parse_args(["bag", "--redetect-windows", "3", "--redetect-threshold", "0.6",
                                      "--redetect-confirm-frames", "2"])
    config = tracker_config_from(args)
    assert (config.redetect_windows, config.redetect_threshold, config.redetect_confirm_frames) == (3, 0.6, 2)
    assert tracker_config_from(build_parser().parse_args(["bag"])).redetect_windows == TrackerConfig().redetect_windows


def test_ground_truth_is_the_start_when_the_roi_topic_is_empty_and_stamps_must_match(config, tmp_path, capsys,
                                                                                     caplog):
    frames, boxes = FLIGHT.frames[:3], FLIGHT.boxes[:3]
    with BagWriter(tmp_path / "empty_roi") as w:  # /init_roi declared, never written (a record cut short)
        w.add_topic(T.ROI, T.ROI_TYPE)
        for i, (frame, box) in enumerate(zip(frames, boxes)):
            header = make_header(1_000_000_000 * (i + 1), "camera")
            w.write(T.IMAGE, stamp_ns(header), rgb_to_image(frame, header))
            w.write(T.GROUNDTRUTH, stamp_ns(header), make_detection(header, tuple(box), 1.0, "t", "gt"))
    with caplog.at_level("WARNING"):
        summary = replay(tmp_path / "empty_roi", None, config, progress=False)
    assert summary.starts == 1 and summary.matched_groundtruth == 3 and summary.scores.num_frames == 3
    assert "ROI topic /init_roi has no messages" in caplog.text

    with BagWriter(tmp_path / "off") as w:  # ground truth 1 ms off its images: matched to none
        for i, (frame, box) in enumerate(zip(frames, boxes)):
            header = make_header(1_000_000_000 * (i + 1), "camera")
            w.write(T.IMAGE, stamp_ns(header), rgb_to_image(frame, header))
            late = make_header(stamp_ns(header) + 1_000_000, "camera")
            w.write(T.GROUNDTRUTH, stamp_ns(late), make_detection(late, tuple(box), 1.0, "t", "gt"))
    common = ["--no-output", "-q", "--checkpoint", config.checkpoint, "--device", "cpu", "--enhance-mode", "never"]
    assert replay_main([str(tmp_path / "off"), *common]) == 1
    assert "no ground-truth box carries an image's header stamp" in capsys.readouterr().err
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert replay_main([str(tmp_path / "off"), "--roi", "60,40,20,20", *common]) == 0
    assert "ground-truth boxes on /groundtruth carry no image's header stamp" in caplog.text


def test_command_line_mistakes_are_one_line_errors_before_the_replay(config, flight_bag, tmp_path, capsys):
    common = ["--no-output", "-q", "--device", "cpu"]
    assert replay_main([str(flight_bag), "--checkpoint", str(tmp_path / "nope.pt"), *common]) == 1
    assert "nope.pt: file not found" in capsys.readouterr().err
    assert replay_main([str(flight_bag), "--checkpoint", config.checkpoint, "--summary-json",
                        str(tmp_path / "no_dir" / "s.json"), *common]) == 1
    assert f"no folder {tmp_path / 'no_dir'} to write it in" in capsys.readouterr().err
    for option, value in (("--max-frames", "0"), ("--scale-16bit", "9000,7000")):
        with pytest.raises(SystemExit):
            replay_main([str(flight_bag), option, value])
        assert f"argument {option}:" in capsys.readouterr().err
