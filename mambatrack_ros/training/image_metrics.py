"""Full-reference image quality (PSNR, SSIM) and the gamma-correction baseline the enhancer must beat."""
from __future__ import annotations

import cv2
import numpy as np


def psnr(pred: np.ndarray, ref: np.ndarray) -> float:
    """Peak signal-to-noise ratio in dB of two uint8 images (inf when identical)."""
    if pred.shape != ref.shape:
        raise ValueError(f"psnr: shapes differ, pred {pred.shape} vs ref {ref.shape}")
    mse = float(np.mean((pred.astype(np.float64) - ref.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0 ** 2 / mse)


def ssim(pred: np.ndarray, ref: np.ndarray) -> float:
    """Mean SSIM (Wang et al. 2004: Gaussian window sigma 1.5, K1 0.01, K2 0.03) on the luma channel."""
    if pred.shape != ref.shape:
        raise ValueError(f"ssim: shapes differ, pred {pred.shape} vs ref {ref.shape}")
    a, b = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float64) if x.ndim == 3 else x.astype(np.float64)
            for x in (pred, ref))
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2

    def blur(x: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(x, (11, 11), 1.5)

    mu_a, mu_b = blur(a), blur(b)
    var_a, var_b = blur(a * a) - mu_a ** 2, blur(b * b) - mu_b ** 2
    cov = blur(a * b) - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))
    return float(s.mean())


def gamma_correct(image: np.ndarray, target_mean: float = 0.45) -> np.ndarray:
    """The classic baseline: one gamma per image that lifts its mean brightness to `target_mean`."""
    x = image.astype(np.float64) / 255.0
    mean = float(np.clip(x.mean(), 1e-3, 0.999))
    gamma = np.log(target_mean) / np.log(mean)
    return np.clip(np.round(255.0 * x ** gamma), 0, 255).astype(np.uint8)
