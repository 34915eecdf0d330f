"""The fast selective scan paths against the sequential reference, forward and backward, and the dispatcher."""
from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mambatrack_ros.model import selective_scan as ss


@pytest.fixture(scope="module")
def fast_kernel() -> None:
    """The CPU kernel compiled at install (setup.py); its absence is a failed install, not a reason to skip."""
    assert ss.fast_scan_available(), ss.fast_scan_error()


def make_inputs(batch, dim, length, n_state, bc="shared", groups=1, softplus=True, seed=0,
                with_d=True, with_z=True, with_bias=True):
    """Inputs in Mamba's ranges; without softplus delta (+ bias) is taken positive, as a real dt is."""
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(batch, dim, length, generator=g)
    if softplus:
        delta = torch.randn(batch, dim, length, generator=g) - 1.0
    else:
        delta = torch.rand(batch, dim, length, generator=g) * 0.3
    A = -torch.rand(dim, n_state, generator=g) * 8.0 - 0.5
    shape = {"shared": (batch, n_state, length), "grouped": (batch, groups, n_state, length),
             "invariant": (dim, n_state)}[bc]
    B = torch.randn(*shape, generator=g)
    C = torch.randn(*shape, generator=g)
    D = torch.randn(dim, generator=g) if with_d else None
    z = torch.randn(batch, dim, length, generator=g) if with_z else None
    bias = None
    if with_bias:
        bias = torch.randn(dim, generator=g) * 0.5 if softplus else torch.rand(dim, generator=g) * 0.05
    return (u, delta, A, B, C, D, z, bias, softplus)


CASES = [  # batch, dim, length, d_state, B/C layout, groups
    (1, 4, 1, 16, "shared", 1),
    (2, 6, 37, 16, "shared", 1),
    (1, 8, 200, 16, "grouped", 2),  # crosses a forward block, Vim's fused two directions
    (2, 12, 19, 8, "grouped", 4),  # the enhancer's four 2D directions
    (1, 6, 23, 5, "grouped", 3),  # d_state padded to 8
    (1, 4, 16, 33, "shared", 1),  # run-time state size (no specialisation)
    (1, 4, 45, 64, "invariant", 1),
]
OPTIONS = [dict(), dict(with_d=False, with_z=False, with_bias=False), dict(softplus=False, with_z=False)]


def _grads(scan, args, dout):
    leaves = [a.detach().clone().requires_grad_(True) if isinstance(a, torch.Tensor) else a for a in args]
    out = scan(*leaves)
    out.backward(dout)
    return out.detach(), [x.grad for x in leaves if isinstance(x, torch.Tensor)]


def _assert_close_rel(got, want, rel):
    scale = want.abs().max().item() + 1e-6
    assert (got - want).abs().max().item() <= rel * scale, f"max abs error beyond {rel} x {scale:.3g}"


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(map(str, c)))
@pytest.mark.parametrize("opts", OPTIONS, ids=["all", "bare", "no-softplus"])
def test_fast_forward_matches_reference(fast_kernel, case, opts):
    batch, dim, length, n_state, bc, groups = case
    args = make_inputs(batch, dim, length, n_state, bc, groups, **opts)
    want = ss.selective_scan_ref(*args)
    got = ss._FastScan.apply(*args)
    assert got.shape == want.shape and got.dtype == want.dtype
    assert (got - want).abs().max().item() <= 1e-4


@pytest.mark.parametrize("case", CASES[1:5] + CASES[6:], ids=lambda c: "-".join(map(str, c)))
@pytest.mark.parametrize("opts", OPTIONS[0::2], ids=["all", "no-softplus"])
def test_fast_backward_matches_reference_autograd(fast_kernel, case, opts):
    batch, dim, length, n_state, bc, groups = case
    args = make_inputs(batch, dim, length, n_state, bc, groups, seed=1, **opts)
    dout = torch.randn(batch, dim, length, generator=torch.Generator().manual_seed(2))
    _, want = _grads(ss.selective_scan_ref, args, dout)
    _, got = _grads(ss._FastScan.apply, args, dout)
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.shape == w.shape
        _assert_close_rel(g, w, 1e-4)


def test_backward_over_several_checkpoint_blocks(fast_kernel):
    """d_state 64 makes the backward split L=600 into 3 recomputed blocks (255 steps each)."""
    args = make_inputs(1, 2, 600, 64, "shared", seed=3)
    dout = torch.randn(1, 2, 600, generator=torch.Generator().manual_seed(4))
    _, want = _grads(ss.selective_scan_ref, args, dout)
    _, got = _grads(ss._FastScan.apply, args, dout)
    for g, w in zip(got, want):
        _assert_close_rel(g, w, 1e-4)


def test_huge_dt_takes_the_clamped_exp_path(fast_kernel):
    """dt up to ~100: exp(dt A) underflows; the kernel's clamped exp2 must still match the reference."""
    u, delta, A, B, C, D, z, bias, softplus = make_inputs(1, 8, 40, 16, seed=8)
    args = (u, delta * 40.0, A, B, C, D, z, bias, softplus)
    dout = torch.randn(1, 8, 40, generator=torch.Generator().manual_seed(9))
    want_out, want = _grads(ss.selective_scan_ref, args, dout)
    got_out, got = _grads(ss._FastScan.apply, args, dout)
    _assert_close_rel(got_out, want_out, 1e-5)
    for g, w in zip(got, want):
        _assert_close_rel(g, w, 1e-4)


def test_threads_split_channels_without_changing_results(fast_kernel):
    args = make_inputs(2, 64, 96, 16, "grouped", groups=2, seed=5)
    dout = torch.randn(2, 64, 96, generator=torch.Generator().manual_seed(6))
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        out1, grads1 = _grads(ss._FastScan.apply, args, dout)
        torch.set_num_threads(2)
        out2, grads2 = _grads(ss._FastScan.apply, args, dout)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(out1, out2)
    for g1, g2 in zip(grads1, grads2):
        _assert_close_rel(g2, g1, 1e-6)  # only the order of the partial sums differs


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float64])
def test_other_dtypes_are_computed_in_fp32_and_returned_as_given(fast_kernel, dtype):
    args = [a.to(dtype) if isinstance(a, torch.Tensor) else a for a in make_inputs(1, 4, 30, 16)]
    want = ss.selective_scan_ref(*args)
    got = ss._FastScan.apply(*args)
    assert got.dtype == dtype
    tol = 1e-4 if dtype == torch.float64 else 2e-2
    _assert_close_rel(got.float(), want.float(), tol)
    _, grads = _grads(ss._FastScan.apply, args, torch.ones_like(args[0]))
    assert all(g.dtype == dtype for g in grads)


def test_empty_sequence(fast_kernel):
    args = make_inputs(1, 4, 0, 16)
    assert ss._FastScan.apply(*args).shape == (1, 4, 0)
    assert ss.selective_scan_ref(*args).shape == (1, 4, 0)


def test_logdepth_path_matches_reference():
    """The pure-torch path used on GPUs without mamba_ssm (device-agnostic, so checked on the CPU)."""
    for bc, groups, length in (("shared", 1, 37), ("grouped", 2, 64), ("invariant", 1, 1)):
        args = make_inputs(2, 4, length, 16, bc, groups)
        _assert_close_rel(ss.selective_scan_logdepth(*args), ss.selective_scan_ref(*args), 1e-5)
    args = make_inputs(1, 4, 21, 16, seed=7)
    dout = torch.randn(1, 4, 21)
    for g, w in zip(_grads(ss.selective_scan_logdepth, args, dout)[1], _grads(ss.selective_scan_ref, args, dout)[1]):
        _assert_close_rel(g, w, 1e-4)


def test_dispatch_default_uses_fast_kernel_and_env_forces_reference(fast_kernel, monkeypatch):
    args = make_inputs(1, 4, 30, 16)
    monkeypatch.delenv(ss.SCAN_ENV, raising=False)
    assert ss.fast_scan_available()
    assert torch.equal(ss.selective_scan_fn(*args), ss._FastScan.apply(*args))
    monkeypatch.setenv(ss.SCAN_ENV, "ref")
    assert torch.equal(ss.selective_scan_fn(*args), ss.selective_scan_ref(*args))
    monkeypatch.setenv(ss.SCAN_ENV, "fastest")
    with pytest.raises(ValueError, match=ss.SCAN_ENV):
        ss.selective_scan_fn(*args)


def test_missing_kernel_falls_back_with_one_warning_saying_how_to_build_it(monkeypatch, caplog):
    """Kernel not installed: one warning naming what is missing and how to build it, then the reference."""
    monkeypatch.setattr(ss, "_ops", None)
    monkeypatch.setattr(ss, "_load_error", None)
    monkeypatch.setattr(ss, "_warned", False)
    monkeypatch.setattr(ss, "_kernel_modules", lambda: ["mambatrack_ros.model._scan_absent"])
    monkeypatch.delenv(ss.SCAN_ENV, raising=False)
    assert not ss.fast_scan_available()
    args = make_inputs(1, 4, 12, 16)
    with caplog.at_level(logging.WARNING, logger=ss.__name__):
        out1 = ss.selective_scan_fn(*args)
        ss.selective_scan_fn(*args)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "_scan_absent is not installed" in warnings[0] and "pip install --no-build-isolation" in warnings[0]
    assert "ninja" not in warnings[0]
    assert torch.equal(out1, ss.selective_scan_ref(*args))
    monkeypatch.setenv(ss.SCAN_ENV, "fast")
    with pytest.raises(RuntimeError, match="_scan_absent is not installed"):
        ss.selective_scan_fn(*args)


def test_portable_kernel_matches_reference_in_its_own_process():
    """The variant for CPUs without AVX2, scan and conv (one TORCH_LIBRARY per process, so not beside the loaded
    one).
    """
    code = f"""
import torch
from mambatrack_ros.model import selective_scan as ss
ss._kernel_modules = lambda: ["{ss.__package__}.{ss.KERNEL_GENERIC}"]
assert ss.fast_scan_available(), ss.fast_scan_error()
from test_selective_scan import make_inputs
args = make_inputs(2, 12, 150, 16, "grouped", 4)
err = (ss._FastScan.apply(*args) - ss.selective_scan_ref(*args)).abs().max().item()
assert err <= 1e-4, err
x, w, b = torch.randn(2, 12, 37) * 3, torch.randn(12, 1, 4), torch.randn(12)
with torch.no_grad():
    conv_err = (ss.causal_conv1d_silu(x, w, b) - ss.causal_conv1d_silu_ref(x, w, b)).abs().max().item()
assert ss._conv_kernel() is not None and conv_err <= 1e-4, conv_err
print("ok", err)
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).parent)
    assert done.returncode == 0 and "ok" in done.stdout, done.stderr[-3000:]


@pytest.mark.parametrize("field, bad", [
    ("delta", torch.zeros(1, 4, 9)),
    ("A", torch.zeros(3, 16)),
    ("B", torch.zeros(1, 16, 9)),
    ("C", torch.zeros(1, 3, 16, 10)),
    ("D", torch.zeros(5)),
    ("z", torch.zeros(1, 4, 11)),
])
def test_bad_shapes_name_the_argument(field, bad):
    u, delta, A, B, C, D, z, bias, softplus = make_inputs(1, 4, 10, 16)
    kwargs = dict(u=u, delta=delta, A=A, B=B, C=C, D=D, z=z, delta_bias=bias, delta_softplus=softplus)
    kwargs[field] = bad
    with pytest.raises(ValueError, match=f"selective_scan: {field} "):
        ss.selective_scan_fn(**kwargs)


@pytest.mark.parametrize("batch, dim, length, width", [(1, 384, 320, 4), (3, 20, 13, 4), (2, 5, 1, 4),
                                                       (1, 9, 40, 1), (2, 16, 8, 3)])
def test_causal_conv_kernel_matches_torch_conv(fast_kernel, batch, dim, length, width):
    """Lengths that are not a multiple of the 8 lanes, shorter than the kernel, and other kernel widths."""
    g = torch.Generator().manual_seed(length)
    x = torch.randn(batch, dim, length, generator=g) * 3
    weight, bias = torch.randn(dim, 1, width, generator=g), torch.randn(dim, generator=g)
    assert ss._conv_kernel() is not None
    with torch.no_grad():
        fast = ss.causal_conv1d_silu(x, weight, bias)
    torch.testing.assert_close(fast, ss.causal_conv1d_silu_ref(x, weight, bias), rtol=1e-5, atol=1e-5)
    assert not torch.equal(fast, ss.causal_conv1d_silu_ref(x.flip(-1), weight, bias).flip(-1)), "not causal"


def test_causal_conv_records_gradients_through_torch(fast_kernel):
    """The kernel has no backward: with a gradient to record, torch's conv runs, and the values agree."""
    x = torch.randn(2, 6, 30, requires_grad=True)
    conv = torch.nn.Conv1d(6, 6, 4, groups=6)
    out = ss.causal_conv1d_silu(x, conv.weight, conv.bias)
    assert out.grad_fn is not None
    out.sum().backward()
    assert x.grad is not None and conv.weight.grad is not None
    with torch.no_grad():
        torch.testing.assert_close(ss.causal_conv1d_silu(x, conv.weight, conv.bias), out.detach(), rtol=1e-5,
                                   atol=1e-5)


def test_kernel_built_before_the_conv_op_warns_once_and_uses_torch(fast_kernel, monkeypatch, caplog):
    monkeypatch.setattr(ss, "_ops", object())
    monkeypatch.setattr(ss, "_conv_checked", False)
    monkeypatch.setattr(ss, "_conv_op", None)
    x, weight, bias = torch.randn(1, 4, 10), torch.randn(4, 1, 4), torch.randn(4)
    with caplog.at_level(logging.WARNING, logger=ss.__name__), torch.no_grad():
        out = ss.causal_conv1d_silu(x, weight, bias)
        ss.causal_conv1d_silu(x, weight, bias)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "predates causal_conv1d_silu" in warnings[0] and "make venv" in warnings[0]
    assert torch.equal(out, ss.causal_conv1d_silu_ref(x, weight, bias))


def test_causal_conv_bad_shapes_say_which(fast_kernel):
    with pytest.raises(RuntimeError, match="causal_conv1d_silu: weight"):
        ss._conv_kernel()(torch.zeros(1, 4, 10), torch.zeros(5, 4), torch.zeros(4))
    with pytest.raises(RuntimeError, match="causal_conv1d_silu: bias"):
        ss._conv_kernel()(torch.zeros(1, 4, 10), torch.zeros(4, 4), torch.zeros(3))
