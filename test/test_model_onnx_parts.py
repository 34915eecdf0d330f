"""The stem and head run by onnxruntime compute what torch computes, and the tracker uses them on the CPU."""
from __future__ import annotations

import logging

import pytest
import torch

from mambatrack_ros.model.checkpoint import load_checkpoint, save_checkpoint
from mambatrack_ros.model.mambatrack import build_model
from mambatrack_ros.model.onnx_parts import OnnxPart, use_onnxruntime
from mambatrack_ros.model.presets import get_preset
from mambatrack_ros.tracking.tracker import Tracker, TrackerConfig

pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def crops() -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(0)  # smooth, image-like crops: a blurred random field
    search = torch.nn.functional.avg_pool2d(torch.rand(2, 3, 264, 264, generator=generator), 9, stride=1)
    return torch.nn.functional.interpolate(search, size=128, mode="area"), search


@pytest.mark.parametrize("preset", ["tiny", "paper"])
def test_swapped_parts_match_torch(preset: str, crops, tmp_path) -> None:
    torch.manual_seed(0)
    path = tmp_path / "w.pt"
    model = build_model(get_preset(preset))
    if model.backbone.ban is not None:  # its projection starts at zero: make its output count
        torch.nn.init.normal_(model.backbone.ban.proj.weight, std=0.05)
    save_checkpoint(path, model)
    reference, swapped = load_checkpoint(path).eval(), load_checkpoint(path).eval()
    parts = ["backbone.stem", "head.ctr", "head.offset", "head.size"]
    assert use_onnxruntime(swapped) == parts + (["backbone.ban"] if model.backbone.ban is not None else [])
    assert isinstance(swapped.backbone.stem, OnnxPart)
    template, search = crops
    with torch.inference_mode():  # batch 2 and both crop sizes go through the one dynamic graph
        want, got = reference(template, search), swapped(template, search)
    for key in ("score_map", "size_map", "offset_map", "pred_boxes"):
        assert torch.allclose(want[key], got[key], atol=1e-4), (key, (want[key] - got[key]).abs().max())


def test_shipped_weights_match_torch(crops) -> None:
    reference, swapped = load_checkpoint("tiny").eval(), load_checkpoint("tiny").eval()
    use_onnxruntime(swapped)
    template, search = crops
    with torch.inference_mode():
        feat = reference.template_features(template)
        assert torch.allclose(feat, swapped.template_features(template), atol=1e-3 * feat.abs().max().item())
        want, got = reference.track(feat, search), swapped.track(feat, search)
    assert torch.allclose(want["score_map"], got["score_map"], atol=1e-4)


def test_runtime_choice_reaches_the_tracker() -> None:
    on_cpu = Tracker(TrackerConfig(device="cpu"))
    assert isinstance(on_cpu.model.backbone.stem, OnnxPart)
    plain = Tracker(TrackerConfig(device="cpu", runtime="torch"))
    assert not any(isinstance(m, OnnxPart) for m in plain.model.modules())
    plain.reconfigure(plain.config.replace(runtime="auto"))  # reloads: the torch model is left untouched
    assert isinstance(plain.model.backbone.stem, OnnxPart)
    with pytest.raises(ValueError, match="runtime must be one of auto, torch, onnxruntime"):
        TrackerConfig(runtime="tensorrt")


class SingularValues(torch.nn.Module):
    """A part onnxruntime cannot take: ONNX has no SVD."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.svd(x)[1][..., :2].unsqueeze(-1).expand(-1, -1, 2, x.shape[-1])


def test_a_part_that_fails_to_export_stays_in_torch(caplog) -> None:
    model = build_model(get_preset("tiny")).eval()
    model.head.size = SingularValues()
    with caplog.at_level(logging.WARNING, logger="mambatrack_ros.model.onnx_parts"):
        swapped = use_onnxruntime(model)
    assert "head.size" not in swapped and "backbone.stem" in swapped
    assert "head.size stays in torch" in caplog.text
    assert isinstance(model.head.size, SingularValues)
