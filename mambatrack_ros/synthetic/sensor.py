"""The night camera: linear scene radiance to an 8-bit RGB frame with real sensor behaviour.

Night footage is dark because few photons arrive, so its noise is signal dependent (shot noise) on top of
a floor (read noise), both amplified by the gain and then stretched by the tone curve in the shadows.
Simulating it in that order, rather than adding Gaussian noise to a dark 8-bit image, gives the noise
structure a night tracker has to survive.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class CameraParams:
    """One camera setting for a whole sequence.

    exposure: multiplies scene radiance (1.0 maps radiance 1.0 to digital white).
    photons: photo-electrons collected at digital white; fewer means more shot noise.
    read_noise: read noise in electrons (the noise floor in the blacks).
    gains: per-channel white-balance error, i.e. the colour cast (R, G, B).
    gamma: display tone curve exponent (output = linear ** (1 / gamma)).
    black_level: digital offset added before the tone curve, so the blacks are not crushed to 0.
    """

    exposure: float
    photons: float
    read_noise: float
    gains: tuple[float, float, float]
    gamma: float = 2.2
    black_level: float = 0.002


def expose(radiance: np.ndarray, rng: np.random.Generator, cam: CameraParams) -> np.ndarray:
    """Return the uint8 RGB frame the camera records for a linear radiance image (H, W, 3) float32."""
    signal = radiance * np.float32(cam.exposure * cam.photons)
    np.maximum(signal, 0.0, out=signal)
    sigma = signal + np.float32(cam.read_noise ** 2)
    np.sqrt(sigma, out=sigma)
    sigma *= rng.standard_normal(signal.shape, dtype=np.float32)
    signal += sigma
    signal *= np.asarray(cam.gains, np.float32) * np.float32((_LEVELS - 1) / cam.photons)
    signal += np.float32(cam.black_level * (_LEVELS - 1) + 0.5)
    np.clip(signal, 0.0, _LEVELS - 1, out=signal)
    return np.take(_tone_lut(cam.gamma), signal.astype(np.uint16))


_LEVELS = 1 << 16  # linear quantisation before the tone curve: fine enough for the stretched blacks


@lru_cache(maxsize=8)
def _tone_lut(gamma: float) -> np.ndarray:
    """The tone curve as a lookup table: a power per pixel costs ten times more than a lookup."""
    lin = np.arange(_LEVELS, dtype=np.float64) / (_LEVELS - 1)
    return np.round(255.0 * lin ** (1.0 / gamma)).astype(np.uint8)
