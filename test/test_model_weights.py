"""Loading public checkpoints (built here with their real key names and shapes) and our own format."""
import math

import pytest
import torch

from mambatrack_ros.model import CheckpointError, build_model, get_preset, load_checkpoint, save_checkpoint
from mambatrack_ros.model.checkpoint import load_matching
from mambatrack_ros.model.language import LanguageEncoder, load_mamba_lm_weights
from mambatrack_ros.model.vim import build_encoder, load_vim_weights


def _mamba_layer(prefix: str, d_model: int, d_state: int = 16) -> dict:
    d_inner, rank = 2 * d_model, math.ceil(d_model / 16)
    return {
        f"{prefix}.norm.weight": torch.rand(d_model),
        f"{prefix}.mixer.in_proj.weight": torch.randn(2 * d_inner, d_model),
        f"{prefix}.mixer.conv1d.weight": torch.randn(d_inner, 1, 4),
        f"{prefix}.mixer.conv1d.bias": torch.randn(d_inner),
        f"{prefix}.mixer.x_proj.weight": torch.randn(rank + 2 * d_state, d_inner),
        f"{prefix}.mixer.dt_proj.weight": torch.randn(d_inner, rank),
        f"{prefix}.mixer.dt_proj.bias": torch.randn(d_inner),
        f"{prefix}.mixer.A_log": torch.rand(d_inner, d_state),
        f"{prefix}.mixer.D": torch.randn(d_inner),
        f"{prefix}.mixer.out_proj.weight": torch.randn(d_model, d_inner),
    }


def _mamba_130m_state(n_layers: int, embedding_key: str) -> dict:
    """mamba-130m keys/shapes (d_model 768, vocab 50280) for the first `n_layers` layers."""
    state = {embedding_key: torch.randn(50280, 768), "backbone.norm_f.weight": torch.rand(768)}
    for i in range(n_layers):
        state.update(_mamba_layer(f"backbone.layers.{i}", 768))
    state["lm_head.weight"] = state[embedding_key]
    return state


@pytest.mark.parametrize("embedding_key", ["backbone.embedding.weight", "backbone.embeddings.weight"])
def test_mamba_130m_loads_with_original_and_hf_names(tmp_path, embedding_key):
    config = get_preset("paper").replace(lm_layers=1)
    encoder = LanguageEncoder(config)
    state = _mamba_130m_state(2, embedding_key)  # file deeper than the model: first layer is used
    path = tmp_path / "pytorch_model.bin"
    torch.save(state, path)
    load_mamba_lm_weights(encoder, path)
    backbone = encoder.lm.backbone
    assert torch.equal(backbone.embedding.weight, state[embedding_key])
    assert torch.equal(backbone.layers[0].mixer.A_log, state["backbone.layers.0.mixer.A_log"])
    assert torch.equal(backbone.norm_f.weight, state["backbone.norm_f.weight"])
    assert not any(p.requires_grad for p in encoder.lm.parameters())  # frozen by default


def test_mamba_lm_shape_mismatch_is_named(tmp_path):
    config = get_preset("paper").replace(lm_layers=1, lm_vocab=50277)
    state = _mamba_130m_state(1, "backbone.embedding.weight")
    path = tmp_path / "lm.bin"
    torch.save(state, path)
    with pytest.raises(CheckpointError,
                       match=r"backbone\.embedding\.weight: file \(50280, 768\) vs model \(50277, 768\)"):
        load_mamba_lm_weights(LanguageEncoder(config), path)


def _vim_s_state(n_layers: int, cls_value: float) -> dict:
    """Vim-S (middle cls token) keys and shapes; patch position p has value row(p) in channel 0."""
    grid = torch.zeros(14, 14, 384)
    grid[..., 0] = torch.arange(14.0)[:, None]
    grid[..., 1] = 0.25
    patches = grid.reshape(1, 196, 384)
    cls = torch.full((1, 1, 384), cls_value)
    state = {
        "patch_embed.proj.weight": torch.randn(384, 3, 16, 16),
        "patch_embed.proj.bias": torch.randn(384),
        "cls_token": torch.randn(1, 1, 384),
        "pos_embed": torch.cat([patches[:, :98], cls, patches[:, 98:]], dim=1),
        "norm_f.weight": torch.rand(384),
        "head.weight": torch.randn(1000, 384),
        "head.bias": torch.randn(1000),
    }
    for i in range(n_layers):
        layer = _mamba_layer(f"layers.{i}", 384)
        mixer = f"layers.{i}.mixer"
        layer.update({
            f"{mixer}.A_b_log": torch.rand(768, 16), f"{mixer}.D_b": torch.randn(768),
            f"{mixer}.conv1d_b.weight": torch.randn(768, 1, 4), f"{mixer}.conv1d_b.bias": torch.randn(768),
            f"{mixer}.x_proj_b.weight": torch.randn(56, 768),
            f"{mixer}.dt_proj_b.weight": torch.randn(768, 24), f"{mixer}.dt_proj_b.bias": torch.randn(768),
        })
        state.update(layer)
    return state


def test_vim_s_loads_middle_cls_layout_and_interpolates_pos_embed(tmp_path):
    state = _vim_s_state(2, cls_value=1000.0)
    path = tmp_path / "vim_s_midclstok.pth"
    torch.save({"model": state}, path)
    encoder = build_encoder(get_preset("paper").replace(depth=2))
    load_vim_weights(encoder, path)
    assert torch.equal(encoder.layers[1].mixer.x_proj_b.weight, state["layers.1.mixer.x_proj_b.weight"])
    assert torch.equal(encoder.stem.proj.weight, state["patch_embed.proj.weight"])
    for pos, side in ((encoder.pos_embed_z, 8), (encoder.pos_embed_x, 16)):
        assert pos.shape == (1, side * side, 384)
        grid = pos.detach().reshape(side, side, 384)
        assert grid.abs().max() < 20  # the cls slot (1000) was not taken for a patch
        torch.testing.assert_close(grid[..., 1], torch.full((side, side), 0.25))
        rows = grid[..., 0]
        assert torch.all(rows[1:].mean(1) > rows[:-1].mean(1))  # row-major: increases down the rows
        torch.testing.assert_close(rows, rows[:, :1].expand(side, side))  # constant along a row


def test_vim_wrong_width_lists_mismatched_keys(tmp_path):
    path = tmp_path / "vim.pth"
    torch.save({"model": _vim_s_state(1, 0.0)}, path)
    encoder = build_encoder(get_preset("tiny").replace(depth=1, stem="patch", match="none", box="center"))
    with pytest.raises(CheckpointError) as info:
        load_vim_weights(encoder, path)
    assert "shape mismatch" in str(info.value)
    assert "layers.0.mixer.dt_proj_b.weight: file (768, 24) vs model (192, 6)" in str(info.value)
    assert "more)" in str(info.value)  # long lists are cut, with a count
    assert str(path) in str(info.value)


def _small_tiny():
    return get_preset("tiny").replace(depth=1, lm_layers=1, template_size=32, search_size=64, match="pixelwise",
                                      box="center")


@pytest.mark.parametrize("half", [False, True])
def test_own_checkpoint_round_trip(tmp_path, half):
    torch.manual_seed(0)
    model = build_model(_small_tiny()).eval()
    path = save_checkpoint(tmp_path / "m.pt", model, extra={"epoch": 3}, half=half)
    loaded = load_checkpoint(path, expect_preset="tiny")
    assert loaded.config == model.config and not loaded.training
    for (key, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        tol = 1e-3 * (a.abs().max().item() + 1) if half and a.is_floating_point() else 0
        torch.testing.assert_close(b, a, atol=tol, rtol=0, msg=key)
    assert torch.load(path, weights_only=True)["epoch"] == 3


def test_own_checkpoint_errors(tmp_path):
    model = build_model(_small_tiny())
    path = save_checkpoint(tmp_path / "tiny.pt", model)
    with pytest.raises(CheckpointError, match="preset 'tiny', expected 'paper'"):
        load_checkpoint(path, expect_preset="paper")
    with pytest.raises(CheckpointError, match="file not found"):
        load_checkpoint(tmp_path / "absent.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a PyTorch checkpoint"):
        load_checkpoint(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": model.state_dict()}, foreign)
    with pytest.raises(CheckpointError, match="no 'format' key"):
        load_checkpoint(foreign)
    payload = torch.load(path, weights_only=True)
    payload["format"] = "mambatrack_ros.checkpoint/0"
    torch.save(payload, foreign)
    with pytest.raises(CheckpointError, match="format"):
        load_checkpoint(foreign)
    payload = torch.load(path, weights_only=True)
    payload["config"]["head_channels"] = model.config.head_channels * 2
    torch.save(payload, foreign)
    with pytest.raises(CheckpointError, match=r"shape mismatch \[head\."):
        load_checkpoint(foreign)


def test_warm_start_copies_what_fits_and_names_the_rest(tmp_path):
    torch.manual_seed(0)
    old = build_model(_small_tiny().replace(stem="patch", match="none", head_channels=32))
    path = save_checkpoint(tmp_path / "old.pt", old)
    new = build_model(_small_tiny())
    unfilled = load_matching(new, path)
    assert torch.equal(new.mlle.estimator.conv1.weight, old.mlle.estimator.conv1.weight)
    assert torch.equal(new.language.cls_token, old.language.cls_token)
    assert any(k.startswith("backbone.stem.features.") for k in unfilled)  # the new stem has no donor
    assert any(k.startswith("head.") for k in unfilled)  # a wider head does not fit
    assert not any(k.startswith(("mlle.", "language.", "cmm.")) for k in unfilled)
