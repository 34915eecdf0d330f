"""The ban matching aid: NanoTrack v3's head with upstream's keys and outputs, read through the stem's projection."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mambatrack_ros.model import CheckpointError, build_model, get_preset
from mambatrack_ros.model.ban import BanMatch, load_nanotrack_head
from mambatrack_ros.model.stems import NanoTrackStem, load_nanotrack_stem

# fp32 on both sides; measured max abs difference 2e-6 on logits up to ~6 and 1e-4 on distances up to ~76
ONNX_TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def pth(shared_data):
    return shared_data / "models" / "nanotrack_pth" / "nanotrackv3.pth"


@pytest.fixture(scope="module")
def stem_maps(shared_data, pth) -> tuple[NanoTrackStem, torch.Tensor, torch.Tensor]:
    """The pretrained stem and its backbone maps of a real template and search crop (target in the middle)."""
    stem = NanoTrackStem()
    load_nanotrack_stem(stem, pth)
    stem.eval()
    frame = cv2.imread(str(sorted((shared_data / "tracking" / "uav123_10fps_boat1" / "img").iterdir())[0]))
    rgb = np.ascontiguousarray(frame[:, :, ::-1])
    crops = [cv2.resize(rgb[350 - r:350 + r, 600 - r:600 + r], (side, side), interpolation=cv2.INTER_AREA)
             for r, side in ((100, 128), (200, 256))]
    z, x = (torch.from_numpy(c).permute(2, 0, 1)[None].float() / 255 for c in crops)
    with torch.no_grad():
        return stem, stem.backbone(z), stem.backbone(x)


def test_head_matches_the_onnx_head_on_real_maps(shared_data, pth, stem_maps) -> None:
    ort = pytest.importorskip("onnxruntime")
    _, feat_z, feat_x = stem_maps
    head = BanMatch(96)
    load_nanotrack_head(head, pth)
    session = ort.InferenceSession(str(shared_data / "models" / "nanotrack_v3" / "nanotrack_head.onnx"))
    want = session.run(None, {"input1": feat_z.numpy(), "input2": feat_x.numpy()})
    with torch.no_grad():
        got = head.head.eval()(feat_z, feat_x)
    for ours, reference in zip(got, want):
        assert ours.shape == reference.shape
        torch.testing.assert_close(ours, torch.from_numpy(reference), atol=ONNX_TOLERANCE, rtol=1e-5)
    foreground = torch.softmax(got[0], 1)[0, 1]
    assert divmod(int(foreground.argmax()), 15) in {(r, c) for r in (6, 7, 8) for c in (6, 7, 8)}, \
        "the target is at the crop centre: upstream's head must find it there"


def test_the_stem_projection_is_folded_into_the_head(pth, stem_maps) -> None:
    stem, feat_z, feat_x = stem_maps
    torch.manual_seed(0)
    torch.nn.init.normal_(stem.neck[0].weight, std=0.2)  # any invertible projection, as a trained one is
    plain, folded = BanMatch(96), BanMatch(96)
    load_nanotrack_head(plain, pth)
    load_nanotrack_head(folded, pth, stem.neck)
    with torch.no_grad():
        want = plain.head.eval()(feat_z, feat_x)
        got = folded.head.eval()(stem.neck(feat_z), stem.neck(feat_x))
    for ours, reference in zip(got, want):
        torch.testing.assert_close(ours, reference, atol=1e-3 * float(reference.abs().max()), rtol=0)


def test_a_fresh_aid_leaves_the_tokens_unchanged_until_trained() -> None:
    """Zero projection: a model warm-started from one without the aid starts where that one was."""
    match = BanMatch(96).eval()
    out = match(torch.rand(2, 96, 8, 8), torch.rand(2, 96, 16, 16))
    assert out.shape == (2, 256, 96) and not out.any()
    torch.nn.init.normal_(match.proj.weight)
    assert match(torch.rand(2, 96, 8, 8), torch.rand(2, 96, 16, 16)).abs().min() > 0


def test_wrong_files_are_refused(pth, tmp_path) -> None:
    with pytest.raises(CheckpointError, match="NanoTrack v3 head .* shape mismatch"):
        load_nanotrack_head(BanMatch(96), pth.parent / "nanotrackv2.pth")  # 64-channel v2 head: shapes differ
    torch.save({"state_dict": {"backbone.features.0.0.weight": torch.zeros(16, 3, 3, 3)}}, tmp_path / "b.pth")
    with pytest.raises(CheckpointError, match="no 'ban_head"):
        load_nanotrack_head(BanMatch(96), tmp_path / "b.pth")


def test_presets_name_the_aid() -> None:
    model = build_model(get_preset("tiny"))
    assert isinstance(model.backbone.ban, BanMatch) and model.backbone.match is not None
    assert build_model(get_preset("tiny").replace(match="pixelwise")).backbone.ban is None
    with pytest.raises(ValueError, match="needs the nanotrack_v3 stem"):
        get_preset("paper").replace(match="ban")


def test_training_loads_the_head_after_the_stem(pth, stem_maps) -> None:
    """``--stem-weights`` then ``--ban-weights``: the head reads the loaded stem's maps as upstream's head reads
    its backbone's; a preset without the aid is refused with its match named.
    """
    from mambatrack_ros.training.cli import _initial_model
    from mambatrack_ros.training.runtime import TrainConfig

    _, feat_z, feat_x = stem_maps
    model = _initial_model(TrainConfig(preset="tiny", stem_weights=str(pth), ban_weights=str(pth)), None,
                           torch.device("cpu")).eval()
    reference = BanMatch(96)
    load_nanotrack_head(reference, pth)
    neck = model.backbone.stem.neck
    with torch.no_grad():
        want = reference.head.eval()(feat_z, feat_x)[0]
        got = model.backbone.ban.head(neck(feat_z), neck(feat_x))[0]
    torch.testing.assert_close(got, want, atol=1e-3 * float(want.abs().max()), rtol=0)
    with pytest.raises(ValueError, match="match 'none', without ban"):
        _initial_model(TrainConfig(preset="paper", ban_weights=str(pth)), None, torch.device("cpu"))
