"""Whole-model shapes, dtypes, the no-language path, the enhancer, the head decode and one training step."""
import pytest
import torch

from mambatrack_ros.model import build_model, generate_heatmap, get_preset, tracking_loss
from mambatrack_ros.model.cmm import CrossModalMamba


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    config = get_preset("tiny").replace(depth=2, lm_layers=1, template_size=32, search_size=64, match="pixelwise",
                                        box="center", mlle_num_blocks=(1, 1, 1))  # every enhancer level has an IFSSM
    return build_model(config)


def test_forward_shapes_and_dtypes(model):
    model.eval()
    template, search = torch.rand(2, 3, 32, 32), torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        text = model.encode_prompt("boat").expand(2, -1)
        out = model(template, search, text)
        plain = model(template, search)
    assert out["score_map"].shape == (2, 1, 4, 4)
    assert out["size_map"].shape == (2, 2, 4, 4) and out["offset_map"].shape == (2, 2, 4, 4)
    assert out["pred_boxes"].shape == (2, 4)
    assert all(v.dtype == torch.float32 for v in out.values())
    assert 0 < out["score_map"].min() and out["score_map"].max() < 1
    assert not torch.allclose(out["score_map"], plain["score_map"])  # language changes the result


def test_forward_rejects_wrong_crop_size(model):
    with pytest.raises(ValueError, match=r"search has shape \(1, 3, 32, 32\), expected \(B, 3, 64, 64\)"):
        model(torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32))


def test_cmm_without_language_is_language_of_ones():
    torch.manual_seed(0)
    cmm = CrossModalMamba(get_preset("paper").replace(embed_dim=16, cmm_d_state=4))
    h_x, h_z = torch.randn(2, 9, 16), torch.randn(2, 4, 16)
    out = cmm(h_x, h_z, None)
    torch.testing.assert_close(out, cmm(h_x, h_z, torch.ones(2, 16)))
    assert out.shape == (2, 13, 16)
    assert not torch.allclose(out, cmm(h_x, h_z, torch.randn(2, 16)))


@pytest.mark.parametrize("size", [(16, 16), (18, 22)])
def test_enhance_any_size_in_unit_range(model, size):
    model.eval()
    with torch.no_grad():
        out = model.enhance(torch.rand(1, 3, *size) * 0.2)
    assert out.shape == (1, 3, *size)
    assert out.min() >= 0 and out.max() <= 1


def test_cal_bbox_decodes_the_peak(model):
    s = 4
    score = torch.zeros(1, 1, s, s)
    score[0, 0, 2, 3] = 0.9  # row 2, column 3
    size = torch.full((1, 2, s, s), 0.1)
    size[0, :, 2, 3] = torch.tensor([0.3, 0.2])
    offset = torch.zeros(1, 2, s, s)
    offset[0, :, 2, 3] = torch.tensor([0.5, 0.25])
    box = model.head.cal_bbox(score, size, offset)
    torch.testing.assert_close(box, torch.tensor([[(3 + 0.5) / s, (2 + 0.25) / s, 0.3, 0.2]]))


def test_heatmap_peaks_at_the_box_centre():
    boxes = torch.tensor([[0.40, 0.40, 0.20, 0.20], [0.0, 0.0, 0.05, 0.05]])  # x, y, w, h
    heat = generate_heatmap(boxes, 256, 16)
    assert heat.shape == (2, 16, 16)
    assert heat[0, 8, 8] == 1 and heat[0].max() == 1 and (heat[0] == 1).sum() == 1
    torch.testing.assert_close(heat[0], heat[0].T)  # square box at the diagonal: symmetric
    assert heat[0, 0, 0] == 0 and heat[0, 8, 9] < 1
    assert heat[1, 0, 0] == 1  # a box at the corner still gets its peak


def test_perfect_box_has_zero_box_losses(model):
    gt = torch.tensor([[0.5, 0.5, 0.3, 0.2]])
    out = {"pred_boxes": gt.clone(), "score_map": torch.full((1, 1, 4, 4), 0.5)}
    _, stats = tracking_loss(out, gt, torch.zeros(1, 4, 4))
    assert stats["Loss/l1"] == 0 and abs(stats["Loss/giou"]) < 1e-6 and stats["IoU"] == pytest.approx(1)


def test_one_optimiser_step_lowers_the_loss(model):
    torch.manual_seed(1)
    model.train()
    template, search = torch.rand(2, 3, 32, 32), torch.rand(2, 3, 64, 64)
    gt_xywh = torch.tensor([[0.3, 0.35, 0.3, 0.25], [0.5, 0.4, 0.2, 0.3]])
    gt_cxcywh = torch.cat([gt_xywh[:, :2] + gt_xywh[:, 2:] / 2, gt_xywh[:, 2:]], dim=1)
    heat = generate_heatmap(gt_xywh, 64, 16)
    ids, lengths = model.tokenize(["bird", "a red car"])
    optimiser = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)

    def loss_now():
        out = model(template, search, model.encode_text(ids, lengths))
        return tracking_loss(out, gt_cxcywh, heat)

    before, stats = loss_now()
    assert set(stats) == {"Loss/total", "Loss/giou", "Loss/l1", "Loss/location", "IoU"}
    optimiser.zero_grad()
    before.backward()
    assert model.language.cls_token.grad is not None  # language branch is trained in tiny
    optimiser.step()
    after, _ = loss_now()
    assert after.item() < before.item()


def test_info_counts_scans_analytically_and_dense_ops_on_meta(capsys):
    from mambatrack_ros.model.info import SCAN_FLOPS_PER_UPDATE, count_flops, main

    cfg = get_preset("tiny").replace(depth=2, template_size=32, search_size=64, match="pixelwise", box="center")
    with torch.device("meta"):
        meta_model = build_model(cfg).eval()
    template = torch.rand(1, 3, 32, 32, device="meta")
    search = torch.rand(1, 3, 64, 64, device="meta")
    dense, scan = count_flops(meta_model, "forward", template, search, None)
    length = 4 + 16
    vim = cfg.depth * (2 * cfg.expand * cfg.embed_dim) * length * cfg.d_state  # 2 directions per layer
    cmm = (2 * cfg.cmm_expand * cfg.embed_dim) * length * cfg.cmm_d_state  # 2 branches
    assert scan * 1e9 == pytest.approx((vim + cmm) * SCAN_FLOPS_PER_UPDATE)
    patch_embed = 2 * 3 * 16 * 16 * cfg.embed_dim * length
    assert dense * 1e9 > patch_embed
    assert main(["--preset", "tiny"]) == 0
    assert "15.9M" in capsys.readouterr().out
