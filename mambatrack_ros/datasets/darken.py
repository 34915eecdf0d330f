"""Seeded low-light simulation: turns daylight frames into plausible night-camera frames.

No public night sequence with reachable ground truth exists, so the enhancer is trained and measured on
daylight footage darkened the way a small UAV camera sees a night scene. The model follows the usual
"unprocess, then re-expose" recipe, in the sensor's linear domain:

1. decode sRGB-ish 8-bit values to linear light (``x ** 2.2``);
2. **exposure drop**: multiply by ``exposure`` (0.05-0.2: 2.3-4.3 stops under);
3. **colour cast**: per-channel gains (street lights are warm, moonlight is blue), mean gain 1;
4. optional **blur** (defocus / motion at long exposure), Gaussian of ``blur_sigma`` px;
5. **shot and read noise**: Gaussian with variance ``shot * signal + read ** 2`` per channel (the
   Poisson-Gaussian sensor model; shot noise dominates in highlights, read noise in the shadows);
6. re-encode to 8 bits and apply the camera's **tone gamma** (``>= 1`` crushes the shadows further).

A typical daylight frame of mean brightness ~110 comes out at ~10-40, the range night benchmarks show.
Every random choice comes from the generator passed in, so a seed reproduces a frame exactly.
Speed: look-up tables for both gamma steps and one normal draw per pixel, so a 1280x720 frame takes
~0.1 s and a 256x256 training crop ~5 ms on one CPU core; darken crops, not full frames, on the fly.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from functools import lru_cache

import cv2
import numpy as np

_DECODE_GAMMA = 2.2
_ENCODE_LEVELS = 4096  # linear values are quantised this finely before the encode look-up table
_DECODE_LUT = ((np.arange(256, dtype=np.float32) / 255.0) ** _DECODE_GAMMA).astype(np.float32)


@dataclass(frozen=True)
class DarkenConfig:
    """Ranges the per-sequence parameters are drawn from (uniformly; ``(a, a)`` fixes a value)."""

    exposure: tuple[float, float] = (0.05, 0.2)
    gamma: tuple[float, float] = (1.0, 1.5)
    shot_noise: tuple[float, float] = (5e-4, 4e-3)
    read_noise: tuple[float, float] = (5e-4, 3e-3)
    cast: float = 0.15
    blur_prob: float = 0.0
    blur_sigma: tuple[float, float] = (0.5, 1.5)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple):
                if len(value) != 2 or not 0 <= value[0] <= value[1]:
                    raise ValueError(f"DarkenConfig.{f.name}: expected (low, high) with 0 <= low <= high, "
                                     f"got {value!r}")
        if not (0 < self.exposure[0] and self.exposure[1] <= 1):
            raise ValueError(f"DarkenConfig.exposure: expected values in (0, 1], got {self.exposure!r}")
        if self.gamma[0] <= 0:
            raise ValueError(f"DarkenConfig.gamma: expected positive values, got {self.gamma!r}")
        if not 0 <= self.cast < 1:
            raise ValueError(f"DarkenConfig.cast: expected 0 <= cast < 1, got {self.cast!r}")
        if not 0 <= self.blur_prob <= 1:
            raise ValueError(f"DarkenConfig.blur_prob: expected a probability, got {self.blur_prob!r}")


@dataclass(frozen=True)
class DarkenParams:
    """One draw from a ``DarkenConfig``: what makes one sequence's night look."""

    exposure: float
    gamma: float
    shot_noise: float
    read_noise: float
    gains: tuple[float, float, float]
    blur_sigma: float  # 0 = no blur


def _generator(rng_or_seed: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(rng_or_seed, np.random.Generator):
        return rng_or_seed
    return np.random.default_rng(rng_or_seed)


def sample_params(rng_or_seed: np.random.Generator | int, config: DarkenConfig = DarkenConfig()
                  ) -> DarkenParams:
    """Draw one set of night-camera parameters."""
    rng = _generator(rng_or_seed)

    def draw(bounds: tuple[float, float]) -> float:
        return float(rng.uniform(bounds[0], bounds[1]))

    exposure, gamma = draw(config.exposure), draw(config.gamma)
    shot, read = draw(config.shot_noise), draw(config.read_noise)
    gains = 1.0 + rng.uniform(-config.cast, config.cast, size=3)
    gains = gains / gains.mean()
    blur = draw(config.blur_sigma) if rng.random() < config.blur_prob else 0.0
    return DarkenParams(exposure, gamma, shot, read, (float(gains[0]), float(gains[1]), float(gains[2])),
                        blur)


def _check_frame(frame: np.ndarray) -> np.ndarray:
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        desc = f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray) else type(frame).__name__
        raise ValueError(f"frame: expected an (H, W, 3) uint8 RGB array, got {desc}")
    return frame


def apply_params(frame: np.ndarray, params: DarkenParams, rng_or_seed: np.random.Generator | int
                 ) -> np.ndarray:
    """Render ``frame`` (RGB uint8) under ``params``; only the sensor noise is drawn from the generator."""
    rng = _generator(rng_or_seed)
    linear = _DECODE_LUT[_check_frame(frame)]
    linear *= np.asarray(params.gains, dtype=np.float32) * np.float32(params.exposure)
    if params.blur_sigma > 0:
        linear = cv2.GaussianBlur(linear, (0, 0), params.blur_sigma)
    std = np.sqrt(np.float32(params.shot_noise) * linear + np.float32(params.read_noise ** 2))
    linear += std * rng.standard_normal(linear.shape, dtype=np.float32)
    idx = np.clip(linear * (_ENCODE_LEVELS - 1) + 0.5, 0, _ENCODE_LEVELS - 1).astype(np.int32)
    return _encode_lut(params.gamma)[idx]


@lru_cache(maxsize=64)
def _encode_lut(gamma: float) -> np.ndarray:
    """Linear level -> display uint8, with the tone gamma folded in (cached: one table per sequence)."""
    levels = np.linspace(0.0, 1.0, _ENCODE_LEVELS)
    return np.round(255.0 * (levels ** (1.0 / _DECODE_GAMMA)) ** gamma).astype(np.uint8)


def darken(frame: np.ndarray, rng_or_seed: np.random.Generator | int, config: DarkenConfig = DarkenConfig()
           ) -> np.ndarray:
    """Darken one RGB uint8 frame with freshly drawn parameters; the same seed gives the same output."""
    rng = _generator(rng_or_seed)
    return apply_params(frame, sample_params(rng, config), rng)


class SequenceDarkener:
    """One night look per sequence, fresh sensor noise per frame, both fixed by ``seed``.

    Frame ``i`` depends only on (seed, i), so frames can be rendered in any order, in parallel, or again
    after an interrupted run, and always come out identical.
    """

    def __init__(self, seed: int, config: DarkenConfig = DarkenConfig()) -> None:
        self.seed = int(seed)
        self.params = sample_params(np.random.default_rng(self.seed), config)

    def __call__(self, frame: np.ndarray, index: int) -> np.ndarray:
        return apply_params(frame, self.params, np.random.default_rng([self.seed, int(index)]))
