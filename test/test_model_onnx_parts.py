"""The parts run by onnxruntime compute what torch computes, and the tracker uses them on the CPU."""
from __future__ import annotations

import logging
import os
import subprocess
import sys

import pytest
import torch

from mambatrack_ros.model import onnx_cache, onnx_parts
from mambatrack_ros.model.checkpoint import load_checkpoint, save_checkpoint
from mambatrack_ros.model.mambatrack import build_model
from mambatrack_ros.model.onnx_parts import OnnxPart, use_onnxruntime
from mambatrack_ros.model.onnx_segments import SegmentedPart
from mambatrack_ros.model.presets import get_preset
from mambatrack_ros.tracking.tracker import Tracker, TrackerConfig

pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def crops() -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(0)  # smooth, image-like crops: a blurred random field
    search = torch.nn.functional.avg_pool2d(torch.rand(2, 3, 264, 264, generator=generator), 9, stride=1)
    return torch.nn.functional.interpolate(search, size=128, mode="area"), search


def expected_parts(model) -> list[str]:
    """What ``use_onnxruntime`` swaps in a model of this layout, in its order (the ``ban`` aid is inside ``fuse``)."""
    towers = ["head.offset", "head.size"] if "center" in model.config.box_parts else []
    return ["fuse", "backbone.stem", "head.ctr", *towers, *(["box"] if model.box is not None else []), "mlle"]


@pytest.mark.parametrize("preset,box", [("tiny", "center"), ("tiny", "ban"), ("tiny", "center+ban"),
                                        ("paper", "center")])
def test_swapped_parts_match_torch(preset: str, box: str, crops, tmp_path) -> None:
    torch.manual_seed(0)
    path = tmp_path / "w.pt"
    config = get_preset(preset).replace(box=box)
    if preset == "paper":  # its layout (patch stem, a full-size enhancer with scans at every level), fewer layers
        config = config.replace(depth=2, mlle_num_blocks=(1, 1, 1), mlle_n_feat=8)
    model = build_model(config)
    if model.backbone.ban is not None:  # its projection starts at zero: make its output count
        torch.nn.init.normal_(model.backbone.ban.proj.weight, std=0.05)
    save_checkpoint(path, model)
    reference, swapped = load_checkpoint(path).eval(), load_checkpoint(path).eval()
    assert use_onnxruntime(swapped) == expected_parts(model)
    assert isinstance(swapped.backbone.stem, OnnxPart) and isinstance(swapped.fuse_runner, SegmentedPart)
    template, search = crops
    with torch.inference_mode():  # batch 2 and both crop sizes go through the one dynamic graph
        text = reference.encode_prompt("the red car").expand(2, -1)
        for prompt in (text, None):  # with no prompt the CMM's other path runs, in torch
            want, got = reference(template, search, prompt), swapped(template, search, prompt)
            for key in ("score_map", "size_map", "offset_map", "pred_boxes"):
                assert torch.allclose(want[key], got[key], atol=1e-4), (key, (want[key] - got[key]).abs().max())
        for crop in (template, search, search[..., :100, :100]):  # 100: not a multiple of 4 x mlle_scale, torch's
            dark = crop * 0.2
            assert torch.allclose(reference.enhance(dark), swapped.enhance(dark), atol=1e-5)


def test_shipped_weights_match_torch(crops) -> None:
    reference, swapped = load_checkpoint("tiny").eval(), load_checkpoint("tiny").eval()
    use_onnxruntime(swapped)
    template, search = crops
    with torch.inference_mode():
        feat = reference.template_features(template)
        assert torch.allclose(feat, swapped.template_features(template), atol=1e-3 * feat.abs().max().item())
        text = reference.encode_prompt("the target").expand(2, -1)
        want, got = reference.track(feat, search, text), swapped.track(feat, search, text)
        assert torch.allclose(want["score_map"], got["score_map"], atol=1e-4)
        assert torch.allclose(want["pred_boxes"], got["pred_boxes"], atol=1e-4)
        dark = search * 0.15
        assert torch.allclose(reference.enhance(dark), swapped.enhance(dark), atol=1e-5)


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


class UnexportableCMM(torch.nn.Module):
    """The CMM's output, through an SVD that onnxruntime cannot take (its result is multiplied by zero)."""

    def __init__(self, cmm: torch.nn.Module) -> None:
        super().__init__()
        self.cmm = cmm

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        out = self.cmm(*args)
        return out + 0.0 * torch.linalg.svdvals(out).sum()


def test_the_ban_aid_gets_its_own_graph_when_the_fused_path_stays_in_torch(crops, caplog) -> None:
    config = get_preset("tiny").replace(box="center")
    reference = build_model(config).eval()
    torch.nn.init.normal_(reference.backbone.ban.proj.weight, std=0.05)
    reference.cmm = UnexportableCMM(reference.cmm)
    swapped = build_model(config).eval()
    swapped.cmm = UnexportableCMM(swapped.cmm)
    swapped.load_state_dict(reference.state_dict())
    with caplog.at_level(logging.WARNING, logger="mambatrack_ros.model.onnx_parts"):
        names = use_onnxruntime(swapped)
    assert "fuse stays in torch" in caplog.text
    assert names[0] == "backbone.stem" and "backbone.ban" in names and swapped.fuse_runner is None
    assert isinstance(swapped.backbone.ban, OnnxPart)
    template, search = crops
    with torch.inference_mode():
        text = reference.encode_prompt("the red car").expand(2, -1)
        want, got = reference(template, search, text), swapped(template, search, text)
        assert torch.allclose(want["score_map"], got["score_map"], atol=1e-4)


def _count_exports(monkeypatch) -> list[str]:
    exported: list[str] = []
    real = torch.onnx.export

    def counting(module, *args, **kwargs):
        exported.append(type(module).__name__)
        return real(module, *args, **kwargs)

    monkeypatch.setattr(onnx_parts.torch.onnx, "export", counting)
    return exported


def test_exported_graphs_are_kept_and_reused_for_the_same_weights(monkeypatch, tmp_path, crops, caplog) -> None:
    monkeypatch.setenv(onnx_cache.CACHE_ENV, str(tmp_path))
    exported = _count_exports(monkeypatch)
    torch.manual_seed(3)
    path = tmp_path / "w.pt"
    save_checkpoint(path, build_model(get_preset("tiny")))
    first = load_checkpoint(path).eval()
    swapped = use_onnxruntime(first)
    assert len(exported) == len(swapped) == len(list((tmp_path / "onnx").glob("*.onnx")))
    again = load_checkpoint(path).eval()
    with caplog.at_level(logging.INFO, logger="mambatrack_ros.model.onnx_parts"):
        assert use_onnxruntime(again) == swapped
    assert len(exported) == len(swapped), "the second load exported again"
    assert f"{len(swapped)} of {len(swapped)} graphs from the cache" in caplog.text
    template, search = crops
    with torch.inference_mode():  # with a prompt, so the fused path's pieces, kept packed, run
        text = first.encode_prompt("a boat").expand(2, -1)
        assert isinstance(again.fuse_runner, SegmentedPart)
        assert torch.equal(first(template, search, text)["score_map"], again(template, search, text)["score_map"])
        assert torch.equal(first.enhance(search * 0.2), again.enhance(search * 0.2))
    changed = load_checkpoint(path).eval()
    with torch.no_grad():
        changed.head.ctr[0][0].weight.mul_(2.0)  # new weights in one part: only that graph is exported again
    use_onnxruntime(changed)
    assert exported[len(swapped):] == ["Sequential"]


def test_the_install_step_leaves_nothing_for_a_tracker_to_export(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv(onnx_cache.CACHE_ENV, str(tmp_path))
    # what make venv runs for the shipped weights, as it runs it: its classes are then __main__'s
    done = subprocess.run([sys.executable, "-m", "mambatrack_ros.model.onnx_parts", "tiny"], capture_output=True,
                          text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-2000:]
    # the fused path (Vim layers and CMM, with the ban aid), stem, the head's score / offset / size towers, the box
    # branch (box: center+ban) and the enhancer
    assert len(list((tmp_path / "onnx").glob("*.onnx"))) == 7
    assert f"7 graphs of 'tiny' in {tmp_path / 'onnx'}" in done.stdout
    exported = _count_exports(monkeypatch)
    tracker = Tracker(TrackerConfig(checkpoint="tiny", device="cpu"))  # as the node loads it
    assert exported == [] and isinstance(tracker.model.backbone.stem, OnnxPart)


def test_a_broken_cached_graph_is_exported_again(monkeypatch, tmp_path, caplog) -> None:
    monkeypatch.setenv(onnx_cache.CACHE_ENV, str(tmp_path))
    torch.manual_seed(4)
    use_onnxruntime(build_model(get_preset("tiny")).eval())
    for graph in (tmp_path / "onnx").glob("*.onnx"):
        graph.write_bytes(graph.read_bytes()[:100])  # truncated, as by a full disk
    exported = _count_exports(monkeypatch)
    torch.manual_seed(4)  # the same weights, so the same keys
    with caplog.at_level(logging.WARNING, logger="mambatrack_ros.model.onnx_parts"):
        model = build_model(get_preset("tiny")).eval()
        swapped = use_onnxruntime(model)
    assert len(exported) == len(swapped) == len(expected_parts(model))
    assert "the cached ONNX graph does not load" in caplog.text


def test_no_cache_when_turned_off_or_unwritable(monkeypatch, tmp_path, caplog) -> None:
    monkeypatch.setenv(onnx_cache.CACHE_ENV, "")
    assert onnx_cache.cache_dir() is None
    assert len(use_onnxruntime(build_model(get_preset("tiny")).eval())) == 6
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(onnx_cache.CACHE_ENV, str(blocker))
    monkeypatch.setattr(onnx_cache, "_warned_unwritable", False)
    with caplog.at_level(logging.WARNING, logger="mambatrack_ros.model.onnx_cache"):
        assert len(use_onnxruntime(build_model(get_preset("tiny")).eval())) == 6
    assert caplog.text.count("cannot keep exported ONNX graphs") == 1


def test_the_cache_keeps_the_most_recently_used_graphs(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv(onnx_cache.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(onnx_cache, "MAX_GRAPHS", 3)
    for i in range(5):
        onnx_cache.store(f"key{i}", b"graph")
        os.utime(tmp_path / "onnx" / f"key{i}.onnx", (1000 + i, 1000 + i))
    onnx_cache.store("key5", b"graph")
    assert sorted(p.stem for p in (tmp_path / "onnx").glob("*.onnx")) == ["key3", "key4", "key5"]
    assert onnx_cache.load("key0") is None and onnx_cache.load("key5") == b"graph"


def test_without_onnx_an_uncached_part_stays_in_torch_with_one_warning(monkeypatch, tmp_path, crops, caplog) -> None:
    monkeypatch.setenv(onnx_cache.CACHE_ENV, str(tmp_path))
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx raises ImportError, as when it is not installed
    exports = _count_exports(monkeypatch)
    model = build_model(get_preset("tiny")).eval()
    with caplog.at_level(logging.WARNING, logger="mambatrack_ros.model.onnx_parts"):
        assert use_onnxruntime(model) == []
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "pip install onnx" in warnings[0].getMessage(), caplog.text
    assert all(name in warnings[0].getMessage() for name in expected_parts(model) + ["backbone.ban"])
    assert exports == []  # nothing was traced in vain
    template, search = crops
    with torch.inference_mode():
        assert model(template, search, model.encode_prompt("a boat").expand(2, -1))["score_map"].isfinite().all()


def test_a_start_from_the_cache_needs_no_onnx_package(monkeypatch, tmp_path, crops) -> None:
    monkeypatch.setenv(onnx_cache.CACHE_ENV, str(tmp_path))
    torch.manual_seed(5)
    path = tmp_path / "w.pt"
    save_checkpoint(path, build_model(get_preset("tiny")))
    exported = use_onnxruntime(load_checkpoint(path).eval())  # the export itself needs onnx (torch's exporter does)
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now raises ImportError, as when it is not installed
    reference, model = load_checkpoint(path).eval(), load_checkpoint(path).eval()
    assert use_onnxruntime(model) == exported and isinstance(model.fuse_runner, SegmentedPart)
    template, search = crops
    with torch.inference_mode():
        text = reference.encode_prompt("a boat").expand(2, -1)
        want, got = reference(template, search, text), model(template, search, text)
        assert torch.allclose(want["score_map"], got["score_map"], atol=1e-4)
        assert torch.allclose(reference.enhance(search * 0.2), model.enhance(search * 0.2), atol=1e-5)
