"""The NanoTrack v3 stem: upstream's keys, the same features as its ONNX export, clear errors for wrong files."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mambatrack_ros.model import CheckpointError, build_model, get_preset
from mambatrack_ros.model.stems import NanoTrackStem, PixelwiseMatch, load_nanotrack_stem

# fp32 on both sides; measured max abs difference 3.5e-5 on features of magnitude up to ~12
ONNX_TOLERANCE = 1e-3


@pytest.fixture(scope="module")
def pth(shared_data):
    return shared_data / "models" / "nanotrack_pth"


@pytest.fixture(scope="module")
def stem(pth) -> NanoTrackStem:
    module = NanoTrackStem()
    load_nanotrack_stem(module, pth / "nanotrackv3.pth")
    return module.eval()


@pytest.mark.parametrize("side", [127, 128, 255, 256])
def test_features_match_the_onnx_backbone_on_a_real_crop(shared_data, stem, side):
    net = cv2.dnn.readNetFromONNX(str(shared_data / "models" / "nanotrack_v3" / "nanotrack_backbone.onnx"))
    frame = cv2.imread(str(sorted((shared_data / "tracking" / "uav123_10fps_boat1" / "img").iterdir())[0]))
    crop_bgr = cv2.resize(frame[150:550, 400:800], (side, side), interpolation=cv2.INTER_AREA)
    net.setInput(crop_bgr.transpose(2, 0, 1)[None].astype(np.float32))  # upstream: BGR 0-255, no norm
    reference = torch.from_numpy(net.forward())
    rgb = torch.from_numpy(np.ascontiguousarray(crop_bgr[:, :, ::-1])).permute(2, 0, 1)[None].float() / 255
    with torch.no_grad():
        ours = stem.backbone(rgb)
    assert ours.shape == reference.shape == (1, 96, (side + 1) // 16, (side + 1) // 16)
    torch.testing.assert_close(ours, reference, atol=ONNX_TOLERANCE, rtol=0)
    assert reference.abs().max() > 1.0, "features must not be trivially small"


def test_batchnorm_keeps_its_running_statistics_in_training_mode(stem):
    stem.train()
    try:
        x = torch.rand(2, 3, 128, 128)
        with torch.no_grad():
            before = stem(x)
            after = stem(x * 0.2)  # a dark batch must not move the statistics
            again = stem(x)
        torch.testing.assert_close(before, again)
        assert not torch.allclose(before, after)
    finally:
        stem.eval()


def test_v2_weights_are_refused_with_the_mismatched_keys(pth):
    with pytest.raises(CheckpointError) as info:
        load_nanotrack_stem(NanoTrackStem(), pth / "nanotrackv2.pth")
    message = str(info.value)
    assert "nanotrackv2.pth" in message and "shape mismatch" in message and "missing keys" in message


def test_a_file_that_is_no_state_dict_is_refused(tmp_path):
    bad = tmp_path / "notes.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="notes.pth: not a PyTorch state dict"):
        load_nanotrack_stem(NanoTrackStem(), bad)
    with pytest.raises(CheckpointError, match="file not found"):
        load_nanotrack_stem(NanoTrackStem(), tmp_path / "missing.pth")
    other = tmp_path / "other.pth"
    torch.save({"state_dict": {"head.weight": torch.zeros(3)}}, other)
    with pytest.raises(CheckpointError, match="no 'backbone.\\*' keys"):
        load_nanotrack_stem(NanoTrackStem(), other)


def test_the_tiny_preset_reads_the_stem_maps_as_its_tokens():
    config = get_preset("tiny")
    assert (config.stem, config.match) == ("nanotrack_v3", "pixelwise+ban")
    model = build_model(config.replace(depth=1, lm_layers=1)).eval()
    with torch.no_grad():
        feat = model.backbone.stem(torch.rand(1, 3, 256, 256))
        out = model(torch.rand(1, 3, 128, 128), torch.rand(1, 3, 256, 256))
    assert feat.shape == (1, 96, 16, 16)
    assert out["score_map"].shape == (1, 1, 16, 16)
    with pytest.raises(ValueError, match="nanotrack_v3 stem gives 96 channels"):
        config.replace(embed_dim=128)


def test_pixelwise_match_ignores_brightness_and_finds_the_template():
    torch.manual_seed(0)
    search = torch.randn(1, 8, 4, 4)
    template = search[:, :, 1:3, 1:3].clone()  # template = a 2x2 window of the search map
    match = PixelwiseMatch(template_tokens=4, dim=4)
    with torch.no_grad():
        match.proj.weight.copy_(torch.eye(4))
        match.proj.bias.zero_()
        sims = match(template, search)
        dimmed = match(template * 0.1, search * 0.3)
    torch.testing.assert_close(sims, dimmed)
    best = sims[0].argmax(dim=0)  # for each template position, the search position most like it
    assert best.tolist() == [5, 6, 9, 10]
