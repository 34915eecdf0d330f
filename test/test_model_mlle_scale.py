"""`mlle_scale`: the enhancer estimated at low resolution and applied at full crop resolution."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mambatrack_ros.datasets.darken import darken
from mambatrack_ros.model.checkpoint import load_checkpoint
from mambatrack_ros.model.mambatrack import build_model, with_mlle_scale
from mambatrack_ros.model.presets import ModelConfig, get_preset
from mambatrack_ros.training.image_metrics import psnr


@pytest.fixture(scope="module")
def tiny():
    """The shipped enhancer weights, at full resolution (the reference the cheap path is measured against)."""
    return with_mlle_scale(load_checkpoint("tiny"), 1)


@pytest.fixture(scope="module")
def dark_crop(shared_data) -> torch.Tensor:
    """A real frame's 256x256 crop, darkened with the training simulation (seeded), as (1, 3, H, W)."""
    frame = cv2.imread(str(sorted((shared_data / "tracking" / "uav123_10fps_boat1" / "img").iterdir())[-1]))
    h, w = frame.shape[:2]
    crop = cv2.cvtColor(frame[h // 2 - 128:h // 2 + 128, w // 2 - 128:w // 2 + 128], cv2.COLOR_BGR2RGB)
    return torch.from_numpy(darken(crop, 3)).permute(2, 0, 1)[None].float() / 255


def to_uint8(t: torch.Tensor) -> np.ndarray:
    return (t[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)


def test_scale_one_is_the_paper_formula_bit_for_bit(tiny):
    """I_en = I_lu + DR(I_lu, F_lu), I_lu = I * L + I, written out from the submodules."""
    img = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(0)) * 0.3
    mlle = tiny.mlle
    assert mlle.scale == 1
    with torch.no_grad():
        feat, illu = mlle.estimator(img)
        lit = img * illu + img
        expected = mlle.restorer(lit, feat) + lit
        assert torch.equal(mlle(img), expected)


@pytest.mark.parametrize("scale, min_psnr", [(2, 34.0), (4, 30.0)])
def test_cheap_path_matches_the_full_path_on_a_real_dark_crop(tiny, dark_crop, scale, min_psnr):
    with torch.no_grad():
        full = tiny.enhance(dark_crop)
        cheap = with_mlle_scale(tiny, scale).enhance(dark_crop)
        identity = dark_crop.clamp(0, 1)
    assert cheap.shape == full.shape
    assert psnr(to_uint8(cheap), to_uint8(full)) >= min_psnr
    assert psnr(to_uint8(identity), to_uint8(full)) < min_psnr - 10  # the enhancer did change the crop a lot


@pytest.mark.parametrize("scale", [1, 2, 4])
@pytest.mark.parametrize("size", [(128, 128), (256, 256), (18, 22), (16, 16), (7, 5), (1, 1)])
def test_every_scale_takes_any_size(scale, size):
    model = build_model(get_preset("tiny").replace(depth=1, lm_layers=1, mlle_scale=scale)).eval()
    with torch.no_grad():
        out = model.enhance(torch.rand(2, 3, *size) * 0.2)
    assert out.shape == (2, 3, *size)
    assert torch.isfinite(out).all() and out.min() >= 0 and out.max() <= 1


def test_cheap_path_keeps_the_weights_keys(tiny):
    assert list(with_mlle_scale(tiny, 4).mlle.state_dict()) == list(tiny.mlle.state_dict())


@pytest.mark.parametrize("bad", [0, -2, 1.5, True, "2"])
def test_config_rejects_a_bad_scale(bad):
    with pytest.raises(ValueError, match="mlle_scale"):
        ModelConfig(mlle_scale=bad)


def test_config_stores_the_scale_and_defaults_old_files_to_one():
    config = get_preset("tiny")
    assert get_preset("paper").mlle_scale == 1 and config.mlle_scale > 1
    assert ModelConfig.from_dict(config.to_dict()) == config
    old = {k: v for k, v in config.to_dict().items() if k != "mlle_scale"}
    assert ModelConfig.from_dict(old).mlle_scale == 1
