"""Bag I/O: both storages round-trip rclpy messages, and broken bags fail with errors that say why."""
from pathlib import Path

import numpy as np
import pytest
import yaml

from mambatrack_ros.bag import topics as T
from mambatrack_ros.bag.convert import main as convert_main
from mambatrack_ros.bag.io import BagError, BagReader, BagThread, BagWriter
from mambatrack_ros.bag.replay import choose_image_topic
from mambatrack_ros.bag.tracking_bag import DEFAULT_START_NS, write_tracking_bag
from msg_adapters import frame_of, make_header, make_string, roi_to_box, stamp_ns, string_text
from msg_adapters.detections import detection_to_track, make_detections

FRAMES = [np.full((24, 32, 3), 10 * i, np.uint8) for i in range(3)]
GT = np.array([[4, 5, 10, 8], [5, 5, 10, 8], [np.nan, np.nan, np.nan, np.nan]])


def _bag(path: Path, storage: str = "mcap", **kwargs) -> Path:
    write_tracking_bag(path, FRAMES, 10.0, prompt="a grey car", groundtruth=GT, storage=storage, **kwargs)
    return path


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_tracking_bag_round_trip(tmp_path, storage):
    bag = _bag(tmp_path / "b", storage)
    with BagReader(bag) as r:
        assert r.topics == {T.IMAGE: T.IMAGE_TYPE, T.PROMPT: T.STRING_TYPE, T.ROI: T.ROI_TYPE,
                            T.GROUNDTRUTH: T.DETECTION_TYPE}
        assert r.counts[T.IMAGE] == 3 and r.counts[T.GROUNDTRUTH] == 2  # the NaN row (absent target) is left out
        msgs = list(r.messages())
        order = [m.topic for m in msgs]
        assert order[:3] == [T.PROMPT, T.ROI, T.IMAGE], "prompt and ROI come before the first frame"
        images = [r.decode(m) for m in msgs if m.topic == T.IMAGE]
        assert [stamp_ns(i.header) for i in images] == [DEFAULT_START_NS, DEFAULT_START_NS + 100_000_000,
                                                         DEFAULT_START_NS + 200_000_000]
        assert all(np.array_equal(frame_of(i), f) for i, f in zip(images, FRAMES))
        gts = [r.decode(m) for m in msgs if m.topic == T.GROUNDTRUTH]
        assert detection_to_track(gts[1]).box == (5.0, 5.0, 10.0, 8.0) and gts[1].id == T.GROUNDTRUTH_ID
        assert stamp_ns(gts[1].header) == stamp_ns(images[1].header)
        assert roi_to_box(r.decode(msgs[1])) == (4.0, 5.0, 10.0, 8.0)
        assert string_text(r.decode(msgs[0])) == "a grey car"


def test_vision_msgs_definition_and_hash_match_upstream(tmp_path):
    with BagWriter(tmp_path / "d") as w:
        w.write(T.DETECTIONS, 1, make_detections(make_header(1, "camera"), (1, 2, 3, 4), 0.5, "car", "1"))
    meta = yaml.safe_load((tmp_path / "d" / "metadata.yaml").read_text())
    topic = meta["rosbag2_bagfile_information"]["topics_with_message_count"][0]["topic_metadata"]
    # The hash of vision_msgs 4.1.x Detection2DArray, as a real ROS install records it.
    assert topic["type_description_hash"] == \
        "RIHS01_214274120007f4a683866481336b70310268cfa107aebe9d594a6acf75bda968"


def test_compressed_images(tmp_path):
    bag = _bag(tmp_path / "c", compressed=True)
    with BagReader(bag) as r:
        assert choose_image_topic(r) == T.COMPRESSED
        first = next(r.decode(m) for m in r.messages([T.COMPRESSED]))
        assert np.abs(frame_of(first).astype(int) - FRAMES[0]).max() <= 3  # JPEG


def test_missing_image_topic_lists_what_the_bag_has(tmp_path):
    with BagWriter(tmp_path / "p") as w:
        w.write(T.PROMPT, 1, make_string("x"))
    with BagReader(tmp_path / "p") as r, pytest.raises(BagError,
                                                       match=r"no image topic.*/prompt \(std_msgs/msg/String, 1"):
        choose_image_topic(r)
    with BagReader(tmp_path / "p") as r, pytest.raises(BagError, match=r"no topic /cam.*it has: /prompt"):
        choose_image_topic(r, "/cam")


def test_corrupt_and_truncated_bags(tmp_path):
    bag = _bag(tmp_path / "m", "mcap")
    data = next(bag.glob("*.mcap"))
    data.write_bytes(data.read_bytes()[: len(data.read_bytes()) // 2])
    with pytest.raises(BagError, match=str(bag)):
        with BagReader(bag) as r:
            list(r.messages())

    bag = _bag(tmp_path / "s", "sqlite3")
    db = next(bag.glob("*.db3"))
    db.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(BagError, match="cannot open|unreadable"):
        with BagReader(bag) as r:
            list(r.messages())

    (tmp_path / "e").mkdir()
    with pytest.raises(BagError, match="no metadata.yaml, and no .mcap or .db3 file: not a rosbag2 bag"):
        BagReader(tmp_path / "e")
    with pytest.raises(BagError, match="no such file"):
        BagReader(tmp_path / "missing")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_bag_folder_without_its_metadata_reads_its_lone_storage_file(tmp_path, storage):
    bag = _bag(tmp_path / "b", storage)
    (bag / "metadata.yaml").unlink()
    with BagReader(bag) as r:
        assert r.counts[T.IMAGE] == 3 and r.path.parent == bag
    data = next(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))
    (bag / f"second{data.suffix}").write_bytes(data.read_bytes())
    with pytest.raises(BagError, match=r"no metadata.yaml, and 2 storage files \(.*\): give the one to read"):
        BagReader(bag)


def test_writer_refuses_to_overwrite(tmp_path):
    _bag(tmp_path / "x")
    with pytest.raises(BagError, match="already exists"):
        BagWriter(tmp_path / "x")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_thread_writes_in_order_and_reports_failures(tmp_path, storage, caplog):
    strict = BagThread(tmp_path / "strict", storage, strict=True, max_queue=2)
    for i in range(5):  # more than the queue holds: put() waits for the thread instead of failing
        strict.write(T.PROMPT, DEFAULT_START_NS + i, make_string(f"prompt {i}"))
    strict.write_raw("/undeclared", DEFAULT_START_NS + 9, b"\x00")
    with pytest.raises(BagError, match="write_raw on /undeclared failed"):
        strict.close()
    with BagReader(tmp_path / "strict") as reader:  # what came before the failure is in the bag, in order
        assert [string_text(reader.decode(m)) for m in reader.messages([T.PROMPT])] == \
            [f"prompt {i}" for i in range(5)]
    lenient = BagThread(tmp_path / "lenient", storage)
    lenient.write_raw("/undeclared", DEFAULT_START_NS, b"\x00")
    lenient.write(T.PROMPT, DEFAULT_START_NS + 1, make_string("after"))
    lenient.close()  # the recorder's writer logs and goes on
    assert "write_raw on /undeclared failed" in caplog.text
    with BagReader(tmp_path / "lenient") as reader:
        assert reader.counts[T.PROMPT] == 1
    with pytest.raises(BagError, match="already exists"):
        BagThread(tmp_path / "lenient", storage)


def test_convert_synthetic_and_video(tmp_path, capsys):
    assert convert_main(["synth", "--seed", "2", "--frames", "3", "--width", "96", "--height", "64",
                         "-o", str(tmp_path / "s"), "--storage", "sqlite3"]) == 0
    with BagReader(tmp_path / "s") as r:
        assert r.counts[T.IMAGE] == 3 and r.counts[T.GROUNDTRUTH] == 3 and r.counts[T.PROMPT] == 1

    import cv2
    video = tmp_path / "v.avi"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 12, (64, 48))
    for i in range(4):
        out.write(np.full((48, 64, 3), 30 * i, np.uint8))
    out.release()
    assert convert_main([str(video), "--roi", "5,6,20,10", "--compressed", "-o", str(tmp_path / "v")]) == 0
    with BagReader(tmp_path / "v") as r:
        assert r.counts[T.COMPRESSED] == 4 and T.GROUNDTRUTH not in r.topics
        assert r.end_ns - r.start_ns >= round(3 / 12 * 1e9)  # frames at the video's 12 fps

    assert convert_main([str(video), "-o", str(tmp_path / "w")]) == 1
    assert "--roi" in capsys.readouterr().err


def _sequence_folder(path: Path, frames: int, rows: list[str]) -> Path:
    import cv2

    (path / "img").mkdir(parents=True)
    for i in range(frames):
        cv2.imwrite(str(path / "img" / f"{i + 1:04d}.jpg"), np.full((48, 64, 3), 20 * i, np.uint8))
    (path / "groundtruth_rect.txt").write_text("\n".join(rows) + "\n")
    return path


def test_a_failed_conversion_leaves_no_bag_and_says_so(tmp_path, capsys):
    folder = _sequence_folder(tmp_path / "seq", 4, ["5,6,20,10"] * 4)
    (folder / "img" / "0003.jpg").write_bytes(b"not a jpeg")
    assert convert_main([str(folder), "-o", str(tmp_path / "bag")]) == 1
    err = capsys.readouterr().err
    assert "cannot read frame 2" in err and "(no bag written)" in err
    assert not (tmp_path / "bag").exists(), "a bag of the first frames would look complete"
    nan_first = _sequence_folder(tmp_path / "nan", 2, ["nan,nan,nan,nan", "5,6,20,10"])
    assert convert_main([str(nan_first), "-o", str(tmp_path / "n")]) == 1
    err = capsys.readouterr().err
    assert "the first ground-truth box (nan, nan, nan, nan) is not a visible target" in err and "--roi" in err
    assert not (tmp_path / "n").exists()


def test_convert_a_folder_of_frames_alone_with_a_roi(tmp_path, capsys):
    frames = _sequence_folder(tmp_path / "mine", 3, ["5,6,20,10"] * 3)
    (frames / "groundtruth_rect.txt").unlink()  # a user's own frames: no ground truth
    assert convert_main([str(frames), "--roi", "5,6,20,10", "-o", str(tmp_path / "bag")]) == 0
    with BagReader(tmp_path / "bag") as r:
        assert r.counts[T.IMAGE] == 3 and T.GROUNDTRUTH not in r.topics
        (roi,) = [roi_to_box(r.decode(m)) for m in r.messages([T.ROI])]
    assert roi == (5, 6, 20, 10)
    assert convert_main([str(frames), "-o", str(tmp_path / "none")]) == 1  # without the ROI nothing says where
    assert "expected groundtruth_rect.txt or groundtruth.txt" in capsys.readouterr().err


def test_convert_refuses_options_it_would_ignore_and_meaningless_numbers(tmp_path, capsys):
    synth = ["synth", "--frames", "3", "--width", "96", "--height", "64"]
    assert convert_main([*synth, "--max-frames", "2", "--roi", "1,1,5,5", "-o", str(tmp_path / "s")]) == 1
    assert "--roi, --max-frames: not used with a synth source" in capsys.readouterr().err
    folder = _sequence_folder(tmp_path / "seq", 2, ["5,6,20,10"] * 2)
    assert convert_main([str(folder), "--groundtruth", str(folder / "groundtruth_rect.txt"), "-o",
                         str(tmp_path / "f")]) == 1
    assert "--groundtruth: not used with a folder source" in capsys.readouterr().err
    for option, value in (("--fps", "0"), ("--fps", "inf"), ("--max-frames", "0"), ("--max-frames", "-2")):
        with pytest.raises(SystemExit):
            convert_main([str(folder), option, value, "-o", str(tmp_path / "x")])
        assert f"argument {option}:" in capsys.readouterr().err
    assert not any((tmp_path / name).exists() for name in ("s", "f", "x"))


def test_a_video_needs_one_ground_truth_row_per_frame(tmp_path, capsys):
    import cv2

    video = tmp_path / "v.avi"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(6):
        out.write(np.full((48, 64, 3), 30 * i, np.uint8))
    out.release()
    short, long = tmp_path / "short.txt", tmp_path / "long.txt"
    short.write_text("5,6,20,10\n" * 4)
    long.write_text("5,6,20,10\n" * 8)
    assert convert_main([str(video), "--groundtruth", str(short), "-o", str(tmp_path / "a")]) == 1
    assert f"has more frames than the 4 rows of {short}" in capsys.readouterr().err
    assert convert_main([str(video), "--groundtruth", str(long), "-o", str(tmp_path / "b")]) == 1
    assert f"has 6 frames but {long} has 8 rows" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    assert convert_main([str(video), "--groundtruth", str(long), "--max-frames", "3", "-o", str(tmp_path / "c")]) == 0
    with BagReader(tmp_path / "c") as r:
        assert r.counts[T.IMAGE] == 3 and r.counts[T.GROUNDTRUTH] == 3


def test_convert_darkens_a_real_sequence(shared_data, tmp_path):
    folder = shared_data / "tracking" / "otb_Crossing"
    if not folder.is_dir():
        pytest.skip(f"{folder} not present")
    convert_main([str(folder), "--max-frames", "2", "-o", str(tmp_path / "day")])
    convert_main([str(folder), "--max-frames", "2", "--darken", "3", "-o", str(tmp_path / "night")])
    means = []
    for name in ("day", "night"):
        with BagReader(tmp_path / name) as r:
            assert r.counts[T.IMAGE] == 2 and r.counts[T.GROUNDTRUTH] == 2
            means.append(np.mean([frame_of(r.decode(m)).mean() for m in r.messages([T.IMAGE])]))
    assert means[1] < 0.6 * means[0]
