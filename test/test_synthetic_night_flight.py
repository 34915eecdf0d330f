"""The synthetic night-flight generator: deterministic, dark, noisy, with ground truth that matches pixels."""
import numpy as np
import pytest

from mambatrack_ros.synthetic.night_flight import NightFlightConfig, NightFlightScene, generate_pair, generate_sequence

SMALL = NightFlightConfig(width=192, height=112, num_frames=24)


def test_same_seed_same_sequence_other_seed_differs():
    a = generate_sequence(SMALL, seed=3)
    b = generate_sequence(SMALL, seed=3)
    c = generate_sequence(SMALL, seed=4)
    assert np.array_equal(a.frames, b.frames) and np.array_equal(a.boxes, b.boxes)
    assert a.prompt == b.prompt and a.attributes == b.attributes
    assert not np.array_equal(a.frames, c.frames)


def test_frames_render_alone_identically():
    seq = generate_sequence(SMALL, seed=11)
    scene = NightFlightScene(SMALL, seed=11)
    for i in (17, 0, 9):  # out of order on purpose
        assert np.array_equal(scene.render(i), seq.frames[i])


def test_shapes_and_ground_truth_inside_the_frame():
    seq = generate_sequence(SMALL, seed=1)
    assert seq.frames.shape == (24, 112, 192, 3) and seq.frames.dtype == np.uint8
    assert seq.boxes.shape == (24, 4) and seq.visibility.shape == (24,)
    x, y, w, h = seq.boxes.T
    assert (w > 1).all() and (h > 1).all()
    assert (x >= 0).all() and (y >= 0).all() and (x + w <= 192).all() and (y + h <= 112).all()
    assert seq.stamps_ns(100)[1] - seq.stamps_ns(100)[0] == round(1e9 / SMALL.fps)
    assert seq.prompt and "low_illumination" in seq.attributes


def test_night_is_dark_and_noisy_but_the_target_has_lights():
    seq = generate_sequence(
        NightFlightConfig(width=320, height=180, num_frames=4, target="vehicle", occlusion=False), seed=2)
    frame = seq.frames[0].astype(np.float64)
    assert frame.mean() < 60, "a night frame should be dark"
    # Sensor noise: neighbouring pixels of a flat dark area differ.
    assert np.abs(np.diff(frame[:20, :20, 1], axis=1)).mean() > 1.0
    x, y, w, h = np.round(seq.boxes[0]).astype(int)
    assert frame[y:y + h, x:x + w].max() > 200, "head- or tail-lights should be bright"


def test_occlusion_hides_the_target_for_a_while():
    cfg = NightFlightConfig(width=192, height=112, num_frames=40, occlusion_frames=6)
    hidden = generate_sequence(cfg, seed=5)
    assert 1 <= (hidden.visibility < 0.05).sum() <= 3 * 6, "the target is hidden, briefly"
    assert (hidden.visibility > 0.95).sum() >= 10
    clear = NightFlightScene(NightFlightConfig(width=192, height=112, num_frames=40, occlusion=False), seed=5)
    assert clear.visibility.min() == 1.0


def test_scale_changes_over_the_flight():
    scene = NightFlightScene(NightFlightConfig(num_frames=90, scale_range=3.0, target="person"), seed=8)
    area = scene.boxes[:, 2] * scene.boxes[:, 3]
    assert area.max() / area.min() > 1.5


def test_pairs_for_training():
    f0, b0, f1, b1, prompt = generate_pair(SMALL, seed=6, max_gap=5)
    assert f0.shape == f1.shape == (112, 192, 3)
    assert len(b0) == len(b1) == 4 and prompt


@pytest.mark.parametrize("field,value", [("target", "boat"), ("num_frames", 0), ("exposure", (0.5, 0.1)),
                                         ("shutter", 2.0)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        NightFlightConfig(**{field: value})


def test_bad_frame_index():
    with pytest.raises(IndexError):
        NightFlightScene(SMALL, seed=0).render(24)


def test_look_away_takes_the_target_out_of_view_and_back_from_the_other_side():
    cfg = NightFlightConfig(width=320, height=180, num_frames=60, fps=10.0, out_of_view=True,
                            out_of_view_frames=10, occlusion=False)
    scene = NightFlightScene(cfg, seed=11)
    away = np.flatnonzero(np.isnan(scene.boxes[:, 0]))
    assert 10 <= len(away) <= 10 + 2 * 6 and np.all(np.diff(away) == 1), "one stretch out of view"
    assert "out_of_view" in scene.attributes and np.all(scene.visibility[away] == 0)
    before, after = scene.boxes[away[0] - 1], scene.boxes[away[-1] + 1]
    centre = np.array([cfg.width, cfg.height]) / 2
    leave, enter = before[:2] + before[2:] / 2 - centre, after[:2] + after[2:] / 2 - centre
    assert np.dot(leave, enter) < 0, "it comes back from the other side of the frame"
    plain = NightFlightScene(NightFlightConfig(width=320, height=180, num_frames=60, fps=10.0, occlusion=False),
                             seed=11)
    start = away[0] - 6  # the pan out starts at most 6 frames (0.6 s) before the target is gone
    assert np.allclose(plain.boxes[:start], scene.boxes[:start]), "the same flight until then"
    assert plain.prompt == scene.prompt and plain.camera == scene.camera
    assert "out_of_view" not in plain.attributes and not np.isnan(plain.boxes).any()
    with pytest.raises(ValueError, match="out_of_view_frames"):
        NightFlightConfig(num_frames=30, fps=10.0, out_of_view=True, out_of_view_frames=20)
