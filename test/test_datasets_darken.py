"""The seeded low-light simulation."""
import numpy as np
import pytest

from mambatrack_ros.datasets.darken import DarkenConfig, SequenceDarkener, apply_params, darken, sample_params


@pytest.fixture
def day() -> np.ndarray:
    rng = np.random.default_rng(7)
    base = np.tile(np.linspace(40, 220, 96, dtype=np.float32)[None, :, None], (64, 1, 3))
    return np.clip(base + rng.normal(0, 10, base.shape), 0, 255).astype(np.uint8)


def test_same_seed_same_frame_and_different_seed_differs(day: np.ndarray) -> None:
    a, b = darken(day, 3), darken(day, 3)
    assert a.dtype == np.uint8 and a.shape == day.shape and a.flags.c_contiguous
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, darken(day, 4))


def test_output_is_night_dark_and_keeps_structure(day: np.ndarray) -> None:
    out = darken(day, 0)
    assert out.mean() < 0.45 * day.mean()
    # The left-to-right ramp survives the noise.
    cols = out.astype(float).mean(axis=(0, 2))
    assert np.corrcoef(cols, np.arange(len(cols)))[0, 1] > 0.9


def test_noise_free_neutral_config_is_a_pure_exposure_and_gamma_map(day: np.ndarray) -> None:
    cfg = DarkenConfig(exposure=(1.0, 1.0), gamma=(1.0, 1.0), shot_noise=(0, 0), read_noise=(0, 0), cast=0.0)
    out = darken(day, 0, cfg)
    assert np.abs(out.astype(int) - day.astype(int)).max() <= 1  # decode + encode round trip


def test_colour_cast_changes_channel_balance() -> None:
    grey = np.full((32, 32, 3), 150, np.uint8)
    cfg = DarkenConfig(shot_noise=(0, 0), read_noise=(0, 0), cast=0.3)
    out = darken(grey, 1, cfg).reshape(-1, 3).mean(axis=0)
    assert out.max() - out.min() > 3


def test_blur_softens_edges() -> None:
    edge = np.zeros((32, 32, 3), np.uint8)
    edge[:, 16:] = 255
    quiet = dict(exposure=(1.0, 1.0), gamma=(1.0, 1.0), shot_noise=(0, 0), read_noise=(0, 0), cast=0.0)
    sharp = darken(edge, 0, DarkenConfig(**quiet))
    soft = darken(edge, 0, DarkenConfig(**quiet, blur_prob=1.0, blur_sigma=(1.5, 1.5)))
    assert sharp[0, 15, 0] == 0 and soft[0, 15, 0] > 20


def test_sequence_darkener_is_order_independent(day: np.ndarray) -> None:
    d = SequenceDarkener(11)
    first = [d(day, i) for i in range(3)]
    again = SequenceDarkener(11)
    np.testing.assert_array_equal(again(day, 2), first[2])
    assert not np.array_equal(first[0], first[1])  # fresh noise per frame
    assert again.params == d.params  # one night look per sequence


def test_params_draw_within_ranges() -> None:
    cfg = DarkenConfig()
    for seed in range(20):
        p = sample_params(seed, cfg)
        assert cfg.exposure[0] <= p.exposure <= cfg.exposure[1]
        assert cfg.gamma[0] <= p.gamma <= cfg.gamma[1]
        assert np.mean(p.gains) == pytest.approx(1.0) and p.blur_sigma == 0.0
    with pytest.raises(ValueError, match="frame: expected an \\(H, W, 3\\) uint8"):
        apply_params(np.zeros((4, 4), np.uint8), p, 0)


@pytest.mark.parametrize("kwargs, field", [
    (dict(exposure=(0.3, 0.1)), "exposure"), (dict(exposure=(0.0, 0.1)), "exposure"),
    (dict(cast=1.5), "cast"), (dict(blur_prob=2.0), "blur_prob"), (dict(gamma=(0.0, 1.0)), "gamma")])
def test_bad_config_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"DarkenConfig.{field}"):
        DarkenConfig(**kwargs)
