"""Selective scan (the S6 recurrence of Mamba): the exact reference and the fast paths behind one call.

`selective_scan_ref` keeps mamba_ssm's `selective_scan_ref` semantics (dt bias, softplus, D skip, z gate,
fp32 state) so that it can serve as the correctness oracle of every faster path. `selective_scan_fn` is what
the model calls; it picks, per call:

- CUDA tensors: mamba_ssm's fused kernel when mamba_ssm is installed, else `selective_scan_logdepth`
  (pure torch, log2(L) parallel steps: few kernel launches, no overflow);
- CPU tensors: the compiled kernel of `csrc/selective_scan.cpp`, built by setup.py when the package is
  installed (an AVX2+FMA and a portable variant) and only loaded here: nothing is compiled, and no build
  lock is waited on, at run time. Missing or unloadable, the reference runs, after one warning.

The same compiled library holds Mamba's causal depth-wise conv1d + SiLU before the scan
(`causal_conv1d_silu`), used on the CPU when no gradient is recorded; its reference is torch's conv.

In an ONNX export each scan is one custom node (`SCAN_OP`, `_ScanNode`), where `onnx_segments` cuts the graph:
onnxruntime runs the ops between the scans, this module the scans.

`MAMBATRACK_SCAN=ref` forces the reference everywhere; `MAMBATRACK_SCAN=fast` forbids the silent fallback
(an error says why the fast path is missing). All paths compute in fp32 and return u's dtype.
"""
from __future__ import annotations

import importlib.util
import logging
import os
import threading
from typing import Any, Optional

import torch
import torch.nn.functional as F
from torch import Tensor

log = logging.getLogger(__name__)

SCAN_ENV = "MAMBATRACK_SCAN"
_MODES = ("auto", "fast", "ref")
KERNEL_AVX2, KERNEL_GENERIC = "_scan_avx2", "_scan_generic"  # extension modules setup.py builds
_REBUILD = ("it is compiled when the package is installed: re-run `make venv`, "
            "`pip install --no-build-isolation -e .` or `colcon build` with a C++17 compiler and this torch")
_lock = threading.Lock()
_ops: Any = None  # torch.ops.mambatrack_scan once loaded
_load_error: Optional[str] = None
_mamba_fn: Any = None
_mamba_checked = False


def _expand_bc(x: Tensor, batch: int, dim: int, length: int) -> Tensor:
    """B or C as (batch, dim, N, L) float32, from (D, N), (B, N, L) or (B, G, N, L)."""
    if x.dim() == 2:  # time-invariant (D, N)
        return x.float()[None, :, :, None].expand(batch, dim, x.shape[1], length)
    if x.dim() == 3:  # (B, N, L), shared by all channels
        return x.float()[:, None].expand(batch, dim, x.shape[1], length)
    groups = x.shape[1]  # (B, G, N, L): channel d uses group d // (D // G)
    return x.float().repeat_interleave(dim // groups, dim=1)


def _discretize(
    u: Tensor, delta: Tensor, A: Tensor, B: Tensor, delta_bias: Optional[Tensor], delta_softplus: bool
) -> tuple[Tensor, Tensor, Tensor]:
    """fp32 (u, exp(dt A), dt B u): the per-step decay and input of the recurrence, (B, D, L, N)."""
    u = u.float()
    delta = delta.float()
    if delta_bias is not None:
        delta = delta + delta_bias[..., None].float()
    if delta_softplus:
        delta = F.softplus(delta)
    batch, dim, length = u.shape
    Bx = _expand_bc(B, batch, dim, length)
    delta_a = torch.exp(torch.einsum("bdl,dn->bdln", delta, A.float()))
    delta_b_u = torch.einsum("bdl,bdnl,bdl->bdln", delta, Bx, u)
    return u, delta_a, delta_b_u


def _finish(y: Tensor, u: Tensor, D: Optional[Tensor], z: Optional[Tensor], dtype: torch.dtype) -> Tensor:
    """D skip and z gate on the scan output y (B, D, L), back to the input dtype."""
    out = y if D is None else y + u * D.float()[:, None]
    if z is not None:
        out = out * F.silu(z.float())
    return out.to(dtype)


def selective_scan_ref(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Optional[Tensor] = None,
    z: Optional[Tensor] = None,
    delta_bias: Optional[Tensor] = None,
    delta_softplus: bool = False,
) -> Tensor:
    """Sequential reference. u, delta, z: (B, D, L); A: (D, N); B, C: (D, N), (B, N, L) or (B, G, N, L)."""
    uf, delta_a, delta_b_u = _discretize(u, delta, A, B, delta_bias, delta_softplus)
    batch, dim, length = uf.shape
    Cx = _expand_bc(C, batch, dim, length)
    state = uf.new_zeros((batch, dim, A.shape[1]))
    ys = []
    # unbind, not indexing: autograd then stacks the L step gradients once instead of scattering each
    # into a full-size zero tensor (which made the reference's backward ~50x slower than its forward).
    for a_i, bu_i, c_i in zip(delta_a.unbind(2), delta_b_u.unbind(2), Cx.unbind(3)):
        state = a_i * state + bu_i
        ys.append(torch.einsum("bdn,bdn->bd", state, c_i))
    y = torch.stack(ys, dim=2) if ys else uf.new_zeros(uf.shape)
    return _finish(y, uf, D, z, u.dtype)


def selective_scan_logdepth(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Optional[Tensor] = None,
    z: Optional[Tensor] = None,
    delta_bias: Optional[Tensor] = None,
    delta_softplus: bool = False,
) -> Tensor:
    """Pure-torch scan in ceil(log2 L) parallel steps (Hillis-Steele over the affine maps h -> a h + b).

    For GPUs without mamba_ssm: a few dozen kernel launches instead of L. It composes the decays
    directly (products of exp(dt A)), so unlike the cumsum/exp(-cumsum) closed form it cannot overflow.
    Memory is O(B D L N) per step, which suits inference; for training on a GPU install mamba_ssm.
    """
    uf, a, h = _discretize(u, delta, A, B, delta_bias, delta_softplus)
    batch, dim, length = uf.shape
    step = 1
    while step < length:
        h = torch.cat([h[:, :, :step], torch.addcmul(h[:, :, step:], a[:, :, step:], h[:, :, :-step])], dim=2)
        if 2 * step < length:
            a = torch.cat([a[:, :, :step], a[:, :, step:] * a[:, :, :-step]], dim=2)
        step *= 2
    y = torch.einsum("bdln,bdnl->bdl", h, _expand_bc(C, batch, dim, length))
    return _finish(y, uf, D, z, u.dtype)


def _check_inputs(
    u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor,
    D: Optional[Tensor], z: Optional[Tensor], delta_bias: Optional[Tensor],
) -> None:
    """Shape errors that name the argument, the same for every path."""
    if u.dim() != 3:
        raise ValueError(f"selective_scan: u must be (batch, dim, len), got shape {tuple(u.shape)}")
    batch, dim, length = u.shape
    if delta.shape != u.shape:
        raise ValueError(f"selective_scan: delta shape {tuple(delta.shape)} != u shape {tuple(u.shape)}")
    if A.dim() != 2 or A.shape[0] != dim:
        raise ValueError(f"selective_scan: A must be (dim={dim}, d_state), got shape {tuple(A.shape)}")
    n_state = A.shape[1]
    for name, x in (("B", B), ("C", C)):
        ok = (
            (x.dim() == 2 and tuple(x.shape) == (dim, n_state))
            or (x.dim() == 3 and tuple(x.shape) == (batch, n_state, length))
            or (x.dim() == 4 and x.shape[0] == batch and x.shape[2:] == (n_state, length)
                and x.shape[1] > 0 and dim % x.shape[1] == 0)
        )
        if not ok:
            raise ValueError(
                f"selective_scan: {name} of shape {tuple(x.shape)} must be (dim, N)=({dim}, {n_state}), "
                f"(batch, N, L)=({batch}, {n_state}, {length}) or (batch, G, N, L) with G dividing {dim}"
            )
    for name, x in (("D", D), ("delta_bias", delta_bias)):
        if x is not None and x.numel() != dim:
            raise ValueError(f"selective_scan: {name} must have dim={dim} elements, got shape {tuple(x.shape)}")
    if z is not None and z.shape != u.shape:
        raise ValueError(f"selective_scan: z shape {tuple(z.shape)} != u shape {tuple(u.shape)}")


def _kernel_modules() -> list[str]:
    """The built kernels this CPU can run, best first: AVX2+FMA where torch's capability probe finds it."""
    avx2 = torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512")
    return [f"{__package__}.{name}" for name in ((KERNEL_AVX2,) if avx2 else ()) + (KERNEL_GENERIC,)]


def _load_fast_scan() -> None:
    """Load the kernel compiled at install (setup.py); never compiles, so it costs milliseconds or fails."""
    global _ops, _load_error
    with _lock:
        if _ops is not None or _load_error is not None:
            return
        names = _kernel_modules()
        problems = []
        for name in names:
            spec = importlib.util.find_spec(name)
            if spec is None or spec.origin is None:
                problems.append(f"{name} is not installed")
                continue
            try:
                torch.ops.load_library(spec.origin)  # registers torch.ops.mambatrack_scan
            except OSError as exc:  # built against another torch
                problems.append(f"{spec.origin} does not load ({exc})")
                continue
            _ops = torch.ops.mambatrack_scan
            return
        _load_error = f"the compiled kernel: {'; '.join(problems)}; {_REBUILD}"


def fast_scan_available() -> bool:
    """Whether the compiled CPU kernel is installed and loads (checked once per process)."""
    _load_fast_scan()
    return _ops is not None


def fast_scan_error() -> Optional[str]:
    """Why the compiled CPU kernel is not used, or None when it is."""
    _load_fast_scan()
    return _load_error


class _FastScan(torch.autograd.Function):
    """The compiled CPU kernel with its compiled backward; saves only the inputs and recomputes states."""

    @staticmethod
    def forward(ctx: Any, u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Optional[Tensor],
                z: Optional[Tensor], delta_bias: Optional[Tensor], delta_softplus: bool) -> Tensor:
        ctx.save_for_backward(u, delta, A, B, C, D, z, delta_bias)
        ctx.delta_softplus = delta_softplus
        out = _ops.selective_scan_fwd(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
        return out.to(u.dtype)

    @staticmethod
    def backward(ctx: Any, dout: Tensor) -> tuple[Optional[Tensor], ...]:
        inputs = ctx.saved_tensors
        grads = _ops.selective_scan_bwd(dout, *inputs, ctx.delta_softplus)
        cast = [None if x is None else g.to(x.dtype) for g, x in zip(grads, inputs)]
        return (*cast, None)


def _mamba_ssm_scan() -> Any:
    """mamba_ssm's selective_scan_fn if it imports, else None (checked once)."""
    global _mamba_fn, _mamba_checked
    if not _mamba_checked:
        _mamba_checked = True
        try:
            from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as fn
            _mamba_fn = fn
        except Exception as exc:  # not installed, or built for another torch / CUDA
            log.info("mamba_ssm not usable (%s); CUDA scans use the pure-torch log-depth path", exc)
    return _mamba_fn


def _scan_mode() -> str:
    mode = os.environ.get(SCAN_ENV, "auto").strip().lower() or "auto"
    if mode not in _MODES:
        raise ValueError(f"{SCAN_ENV}={mode!r}: expected one of {', '.join(_MODES)}")
    return mode


_warned = False


def _warn_fallback() -> None:
    global _warned
    if not _warned:
        _warned = True
        log.warning("fast selective scan unavailable, using the sequential reference (tens of times slower): "
                    "%s. Set %s=ref to silence this", _load_error, SCAN_ENV)


def selective_scan_fn(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Optional[Tensor] = None,
    z: Optional[Tensor] = None,
    delta_bias: Optional[Tensor] = None,
    delta_softplus: bool = False,
) -> Tensor:
    """The scan every model block calls (mamba_ssm's `selective_scan_fn` semantics); the fastest path. In an
    ONNX export it is one ``SCAN_OP`` node (`_ScanNode`).
    """
    _check_inputs(u, delta, A, B, C, D, z, delta_bias)
    args = (u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    if torch.onnx.is_in_onnx_export():
        return _ScanNode.apply(*args)
    return _run_scan(*args)


def _run_scan(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D: Optional[Tensor], z: Optional[Tensor],
              delta_bias: Optional[Tensor], delta_softplus: bool) -> Tensor:
    args = (u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    mode = _scan_mode()
    if mode == "ref":
        return selective_scan_ref(*args)
    if u.device.type != "cpu":
        mamba = _mamba_ssm_scan() if u.is_cuda else None
        if mamba is not None:
            return mamba(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
        return selective_scan_logdepth(*args)
    if not fast_scan_available():
        if mode == "fast":
            raise RuntimeError(f"{SCAN_ENV}=fast: the fast selective scan is unavailable: {_load_error}")
        _warn_fallback()
        return selective_scan_ref(*args)
    return _FastScan.apply(*args)


SCAN_OP = "mambatrack::SelectiveScan"
SCAN_INPUTS = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")  # the node's inputs: those not None, in order


class _ScanNode(torch.autograd.Function):
    """The scan as one custom node of an ONNX graph, which ``onnx_segments`` cuts the graph at and runs by
    ``run_scan_node``. onnxruntime has no such op and the recurrence has no good ONNX form; the parts between
    the scans, many small ops, are what onnxruntime runs faster. The trace computes the real scan, so the shapes
    after it are right.
    """

    @staticmethod
    def forward(ctx: Any, *args: Any) -> Tensor:
        return _run_scan(*args)

    @staticmethod
    def symbolic(g: Any, *args: Any) -> Any:
        *tensors, delta_softplus = args
        present = [(name, x) for name, x in zip(SCAN_INPUTS, tensors) if x is not None]  # None stays Python's
        out = g.op(SCAN_OP, *(x for _, x in present), inputs_s=",".join(name for name, _ in present),
                   delta_softplus_i=int(delta_softplus))
        return out.setType(tensors[0].type().with_dtype(torch.float32))  # u's shape, in fp32


def run_scan_node(inputs: dict[str, Tensor], delta_softplus: bool) -> Tensor:
    """A ``SCAN_OP`` node's output from its named inputs (``SCAN_INPUTS``; a missing one is None)."""
    return _run_scan(*(inputs.get(name) for name in SCAN_INPUTS), delta_softplus)


_conv_checked = False
_conv_op: Any = None


def _conv_kernel() -> Any:
    """The compiled conv op, or None when the kernel is missing or was built before the op existed (warned once)."""
    global _conv_checked, _conv_op
    if not _conv_checked:
        _conv_checked = True
        if fast_scan_available():
            try:
                _conv_op = _ops.causal_conv1d_silu_fwd
            except (AttributeError, RuntimeError):
                log.warning("the installed scan kernel predates causal_conv1d_silu, so torch's conv runs instead "
                            "(slower at batch 1); %s", _REBUILD)
    return _conv_op


def causal_conv1d_silu_ref(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """SiLU(causal depth-wise conv1d(x) + bias): x (B, D, L), weight (D, 1, W), bias (D,) -> (B, D, L)."""
    width, length = weight.shape[-1], x.shape[-1]
    return F.silu(F.conv1d(x, weight, bias, padding=width - 1, groups=x.shape[1])[..., :length])


def causal_conv1d_silu(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """``causal_conv1d_silu_ref``, by the compiled kernel where it applies: a CPU tensor with no gradient to
    record (the kernel has no backward), and ``MAMBATRACK_SCAN`` not ``ref``.
    """
    needs_grad = torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad or bias.requires_grad)
    exporting = torch.onnx.is_in_onnx_export()  # the reference is plain ONNX ops
    if x.device.type == "cpu" and not needs_grad and not exporting and _scan_mode() != "ref":
        op = _conv_kernel()
        if op is not None:
            return op(x, weight.reshape(weight.shape[0], -1), bias).to(x.dtype)
    return causal_conv1d_silu_ref(x, weight, bias)
