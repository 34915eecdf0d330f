"""The ban matching aid: NanoTrack v3's head with upstream's keys and outputs, read through the stem's projection."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mambatrack_ros.model import CheckpointError, build_model, get_preset, load_checkpoint, save_checkpoint
from mambatrack_ros.model.ban import BanBox, BanHead, BanMatch, BoxBranch, load_nanotrack_head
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
    load_nanotrack_head(head.head, pth)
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
    load_nanotrack_head(plain.head, pth)
    load_nanotrack_head(folded.head, pth, stem.neck)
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
        load_nanotrack_head(BanHead(), pth.parent / "nanotrackv2.pth")  # 64-channel v2 head: shapes differ
    torch.save({"state_dict": {"backbone.features.0.0.weight": torch.zeros(16, 3, 3, 3)}}, tmp_path / "b.pth")
    with pytest.raises(CheckpointError, match="no 'ban_head"):
        load_nanotrack_head(BoxBranch(), tmp_path / "b.pth")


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
    load_nanotrack_head(reference.head, pth)
    neck = model.backbone.stem.neck
    with torch.no_grad():
        want = reference.head.eval()(feat_z, feat_x)[0]
        got = model.backbone.ban.head(neck(feat_z), neck(feat_x))[0]
    torch.testing.assert_close(got, want, atol=1e-3 * float(want.abs().max()), rtol=0)
    with pytest.raises(ValueError, match="match 'none', without ban"):
        _initial_model(TrainConfig(preset="paper", ban_weights=str(pth)), None, torch.device("cpu"))


def test_the_box_branch_decodes_upstream_boxes_onto_the_tokens(pth, stem_maps) -> None:
    """``box: ban``: each token's box is the mean of the boxes of the up to four cells around it, each decoded as
    upstream decodes it (the cell's point minus / plus its distances, on the 256 crop).
    """
    _, feat_z, feat_x = stem_maps
    head, box = BanHead(), BanBox(get_preset("tiny"))
    load_nanotrack_head(head, pth)
    load_nanotrack_head(box.branch, pth)
    with torch.no_grad():
        dist = head.eval()(feat_z, feat_x)[1][0].double()  # (4, 15, 15): left, top, right, bottom
        maps = box.eval()(feat_z, feat_x)[0].double()  # (4, 16, 16): w, h, then the centre's offset
    points = (torch.arange(15, dtype=torch.float64) - 7) * 16 + 128
    for row, col in ((7, 7), (3, 10), (12, 5)):
        cells = [(r, c) for r in (row - 1, row) for c in (col - 1, col)]
        x1 = np.mean([points[c] - dist[0, r, c] for r, c in cells])
        y1 = np.mean([points[r] - dist[1, r, c] for r, c in cells])
        x2 = np.mean([points[c] + dist[2, r, c] for r, c in cells])
        y2 = np.mean([points[r] + dist[3, r, c] for r, c in cells])
        want = torch.tensor([(x2 - x1) / 256, (y2 - y1) / 256, (x1 + x2) / 32 - col, (y1 + y2) / 32 - row])
        torch.testing.assert_close(maps[:, row, col], want.double(), atol=1e-4, rtol=0)
    w, h = maps[0, 7:9, 7:9].mean().item() * 256, maps[1, 7:9, 7:9].mean().item() * 256
    assert 20 < w < 200 and 20 < h < 200, "the boat fills part of the crop's middle, not nothing or all of it"


def test_training_loads_the_box_branch_after_the_stem(pth, stem_maps) -> None:
    """``--box ban --box-weights``: the box half of upstream's head, through the stem's projection; refused for a
    model without the ban box.
    """
    from mambatrack_ros.training.cli import _initial_model
    from mambatrack_ros.training.runtime import TrainConfig

    _, feat_z, feat_x = stem_maps
    model = _initial_model(TrainConfig(preset="tiny", box="ban", stem_weights=str(pth), box_weights=str(pth)), None,
                           torch.device("cpu")).eval()
    reference = BoxBranch()
    load_nanotrack_head(reference, pth)
    neck = model.backbone.stem.neck
    with torch.no_grad():
        want = reference.eval().box_tower(feat_z, feat_x)
        got = model.box.branch.box_tower(neck(feat_z), neck(feat_x))
    torch.testing.assert_close(got, want, atol=1e-3 * float(want.abs().max()), rtol=0)
    with pytest.raises(ValueError, match="has box 'center', without ban"):
        _initial_model(TrainConfig(preset="tiny", box_weights=str(pth)), None, torch.device("cpu"))


def test_presets_name_the_box() -> None:
    ban = build_model(get_preset("tiny").replace(box="ban"))
    assert isinstance(ban.box, BanBox) and not hasattr(ban.head, "size"), "box: ban has no size tower to run"
    centre = build_model(get_preset("tiny"))
    assert centre.box is None and hasattr(centre.head, "size")
    with pytest.raises(ValueError, match="box='ban' reads NanoTrack v3's head"):
        get_preset("paper").replace(box="ban")
    both = build_model(get_preset("tiny").replace(box="center+ban"))
    assert isinstance(both.box, BanBox) and hasattr(both.head, "size")
    with pytest.raises(ValueError, match=r"use one of center, ban, center\+ban"):
        get_preset("tiny").replace(box="corner")


def test_a_ban_box_checkpoint_keeps_its_box(tmp_path) -> None:
    """A file trained with ``--box ban`` loads as that model from its stored config, as the node and the
    evaluation load it, not as the preset's default ``center``; its half-precision maps match the model's.
    """
    torch.manual_seed(0)
    model = build_model(get_preset("tiny").replace(box="ban", depth=1, lm_layers=1)).eval()
    loaded = load_checkpoint(save_checkpoint(tmp_path / "ban.pt", model, half=True), expect_preset="tiny")
    assert loaded.config.box == "ban" and isinstance(loaded.box, BanBox)
    template, search = torch.rand(1, 3, 128, 128), torch.rand(1, 3, 256, 256)
    with torch.no_grad():
        want, got = model(template, search), loaded.eval()(template, search)
    for key in ("size_map", "offset_map"):  # measured: 3e-5 and 1e-6 of the largest value
        torch.testing.assert_close(got[key], want[key], atol=1e-3 * float(want[key].abs().max()), rtol=0, msg=key)


def test_fused_boxes_take_the_branch_where_the_two_agree_and_the_head_where_they_do_not() -> None:
    model = build_model(get_preset("tiny").replace(box="center+ban", depth=1, lm_layers=1))
    head_size, head_offset = torch.full((1, 2, 1, 3), 0.2), torch.zeros(1, 2, 1, 3)
    # cells: the same box; 5 % wider (agreeing: the branch's); 3x wider (disagreeing: the head's)
    ban_size = torch.tensor([[[[0.2, 0.21, 0.6]], [[0.2, 0.2, 0.2]]]])
    ban_offset = torch.full((1, 2, 1, 3), 0.4)
    size, offset = model._fuse_boxes(head_size, head_offset, ban_size, ban_offset)
    torch.testing.assert_close(size[0, :, 0, 0], torch.tensor([0.2, 0.2]))
    assert abs(float(size[0, 0, 0, 1]) - 0.21) < 0.0005 and float(offset[0, 0, 0, 1]) > 0.38
    assert abs(float(size[0, 0, 0, 2]) - 0.2) < 1e-4 and abs(float(offset[0, 0, 0, 2])) < 1e-4
    with pytest.raises(ValueError, match="box_agreement=0.0 must be > 0"):
        get_preset("tiny").replace(box_agreement=0.0)


def test_export_adds_the_box_branch_to_a_centre_box_file(pth, tmp_path) -> None:
    """``mambatrack-train export --box-weights``, as the shipped file was made: the centre-box model's weights
    kept, the branch upstream's, the config and the file's record saying so."""
    from mambatrack_ros.training.cli import main

    torch.manual_seed(0)
    centre = build_model(get_preset("tiny").replace(depth=1, lm_layers=1)).eval()
    source = save_checkpoint(tmp_path / "centre.pt", centre)
    out = tmp_path / "fused.pt"
    assert main(["export", str(source), str(out), "--box-weights", str(pth), "--box-agreement", "0.25"]) == 0
    fused = load_checkpoint(out)
    assert (fused.config.box, fused.config.box_agreement) == ("center+ban", 0.25) and isinstance(fused.box, BanBox)
    for key, value in centre.state_dict().items():
        torch.testing.assert_close(fused.state_dict()[key], value, msg=key)
    want = BoxBranch()
    load_nanotrack_head(want, pth, centre.backbone.stem.neck)
    torch.testing.assert_close(fused.box.branch.state_dict(), want.state_dict())
    assert torch.load(out, weights_only=False)["trained"]["box"]["trained"] is False
    assert main(["export", str(out), str(tmp_path / "twice.pt"), "--box-weights", str(pth)]) == 2
