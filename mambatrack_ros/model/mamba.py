"""Mamba building blocks shared by the visual, language, cross-modal and enhancer parts.

Every selective scan of the model goes through `ssm_scan`, which runs K independent scan "branches"
(directions, or modalities) as one `selective_scan_fn` call with K groups of B/C: the scan is the
expensive, latency-bound step on a CPU, so one call over K*d channels beats K calls over d channels.
Parameter names follow the public checkpoints (state-spaces/mamba, hustvl/Vim) so loading is a rename.
"""
from __future__ import annotations

import math
from contextlib import contextmanager
from typing import Iterator, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .selective_scan import causal_conv1d_silu, selective_scan_fn

# Set by `scan_shapes_only`: a list collecting (batch, channels, length, d_state) of every scan.
_shape_log: Optional[list[tuple[int, int, int, int]]] = None


@contextmanager
def scan_shapes_only() -> Iterator[list[tuple[int, int, int, int]]]:
    """Within this block `ssm_scan` records its shape and returns zeros instead of scanning.

    For FLOP counting (`info.py`): dense ops are counted by torch's FlopCounterMode, scans analytically
    from the recorded shapes, and the model can run on the "meta" device. Outputs are meaningless.
    """
    global _shape_log
    previous, _shape_log = _shape_log, []
    try:
        yield _shape_log
    finally:
        _shape_log = previous


class RMSNorm(nn.Module):
    """RMSNorm computed in fp32 (mamba_ssm's `RMSNorm`, no bias)."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        xf = x.float()
        out = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return (out * self.weight.float()).to(x.dtype)


class DropPath(nn.Module):
    """Stochastic depth per sample (Vim trains with drop_path 0.05)."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
        return x * mask / keep


def dt_rank_for(d_model: int) -> int:
    """Mamba's dt_rank="auto"."""
    return math.ceil(d_model / 16)


def init_dt_proj(linear: nn.Linear, dt_min: float = 1e-3, dt_max: float = 0.1, floor: float = 1e-4) -> None:
    """Mamba's dt init: weight ~ U(+-rank^-0.5); softplus(bias) log-uniform in [dt_min, dt_max]."""
    std = linear.in_features ** -0.5
    nn.init.uniform_(linear.weight, -std, std)
    dt = torch.exp(torch.rand(linear.out_features) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
    dt = dt.clamp(min=floor)
    with torch.no_grad():
        linear.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # inverse softplus
    linear.bias._no_reinit = True  # type: ignore[attr-defined]


def a_log_init(d_inner: int, d_state: int, copies: int = 1) -> Tensor:
    """S4D-real init A = -(1..N), stored as log; `copies` stacks branches along channels."""
    a = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(d_inner * copies, 1)
    return torch.log(a)


def init_mamba_weights(module: nn.Module, n_layer: int) -> None:
    """mamba_ssm `_init_weights`: zero Linear biases (except dt), N(0, .02) embeddings, and out_proj
    rescaled by 1/sqrt(n_layer) (prenorm residual rescaling).
    """
    for sub in module.modules():
        if isinstance(sub, nn.Linear) and sub.bias is not None and not getattr(sub.bias, "_no_reinit", False):
            nn.init.zeros_(sub.bias)
        elif isinstance(sub, nn.Embedding):
            nn.init.normal_(sub.weight, std=0.02)
    for name, p in module.named_parameters():
        if name.endswith("out_proj.weight"):
            nn.init.kaiming_uniform_(p, a=math.sqrt(5))
            with torch.no_grad():
                p /= math.sqrt(n_layer)


def ssm_scan(
    xs: Tensor,
    k: int,
    x_proj_w: Tensor,
    dt_proj_w: Tensor,
    dt_proj_b: Tensor,
    a_log: Tensor,
    d_skip: Tensor,
    z: Optional[Tensor] = None,
) -> Tensor:
    """K S6 branches in one scan call.

    xs: (B, K*d, L) (already conv'd and SiLU'd); x_proj_w: (K, R+2N, d); dt_proj_w: (K, d, R);
    dt_proj_b, d_skip: (K*d,); a_log: (K*d, N); z: (B, K*d, L) gate or None. Returns (B, K*d, L).
    """
    batch, kd, length = xs.shape
    d = kd // k
    n_state = a_log.shape[1]
    rank = dt_proj_w.shape[-1]
    # batched products, not einsum: the same sums, and onnxruntime's Einsum is several times slower than its MatMul
    x_dbl = torch.matmul(x_proj_w, xs.reshape(batch, k, d, length))  # (B, K, R+2N, L)
    dt_in, b_in, c_in = torch.split(x_dbl, [rank, n_state, n_state], dim=2)
    delta = torch.matmul(dt_proj_w, dt_in).reshape(batch, kd, length)
    if k == 1:
        b_in, c_in = b_in[:, 0], c_in[:, 0]
    if _shape_log is not None:
        _shape_log.append((batch, kd, length, n_state))
        return torch.zeros_like(xs, dtype=torch.float32)
    return selective_scan_fn(
        xs.contiguous(), delta.contiguous(), -torch.exp(a_log.float()), b_in.contiguous(), c_in.contiguous(),
        d_skip.float(), None if z is None else z.contiguous(), delta_bias=dt_proj_b.float(), delta_softplus=True,
    )


Branch = tuple[nn.Conv1d, nn.Linear, nn.Linear, Tensor, Tensor]  # conv1d, x_proj, dt_proj, A_log, D


def branch_layers(d_inner: int, d_state: int, d_conv: int, dt_rank: int) -> tuple[nn.Conv1d, nn.Linear, nn.Linear]:
    """The per-branch layers of a Mamba mixer: depthwise causal conv1d, x_proj, dt_proj (dt-initialised)."""
    conv = nn.Conv1d(d_inner, d_inner, d_conv, groups=d_inner, padding=d_conv - 1)
    x_proj = nn.Linear(d_inner, dt_rank + 2 * d_state, bias=False)
    dt_proj = nn.Linear(dt_rank, d_inner, bias=True)
    init_dt_proj(dt_proj)
    return conv, x_proj, dt_proj


def _stacked(branches: list[Branch]) -> tuple[Tensor, ...]:
    """The K branches' weights stacked as one scan call takes them. While no gradient is recorded they are
    cached on the first conv: at batch 1 the seven concatenations cost about as much as a layer's conv.

    The cache is keyed on every weight's storage and version, so loading or moving the weights restacks them.
    With a gradient to record they are always stacked afresh, so training sees its own weights; so are weights
    made inside ``torch.inference_mode``, which keep no version to key on.
    """
    def stack() -> tuple[Tensor, ...]:
        return (torch.cat([b[0].weight for b in branches]), torch.cat([b[0].bias for b in branches]),
                torch.stack([b[1].weight for b in branches]), torch.stack([b[2].weight for b in branches]),
                torch.cat([b[2].bias for b in branches]), torch.cat([b[3] for b in branches]),
                torch.cat([b[4] for b in branches]))

    weights = [t for b in branches for t in (b[0].weight, b[0].bias, b[1].weight, b[2].weight, b[2].bias, b[3], b[4])]
    if torch.is_grad_enabled() or any(t.is_inference() for t in weights):
        return stack()
    owner = branches[0][0]
    key = tuple((t.data_ptr(), t._version) for t in weights)
    cached = getattr(owner, "_stacked_cache", None)
    if cached is None or cached[0] != key:
        cached = owner._stacked_cache = (key, stack())
    return cached[1]


def conv_and_scan(xs: Tensor, zs: Optional[Tensor], branches: list[Branch]) -> Tensor:
    """Causal conv1d + SiLU + S6 for K branches stacked along channels; xs, zs: (B, K*d, L)."""
    conv_w, conv_b, x_proj_w, dt_proj_w, dt_proj_b, a_log, d_skip = _stacked(branches)
    return ssm_scan(causal_conv1d_silu(xs, conv_w, conv_b), len(branches), x_proj_w, dt_proj_w, dt_proj_b, a_log,
                    d_skip, zs)


class MambaMixer(nn.Module):
    """The causal Mamba (S6) mixer of mamba_ssm `Mamba` (language branch; mamba-130m names)."""

    def __init__(self, d_model: int, d_state: int = 16, d_conv: int = 4, expand: int = 2) -> None:
        super().__init__()
        self.d_model = d_model
        self.d_state = d_state
        self.d_inner = expand * d_model
        self.dt_rank = dt_rank_for(d_model)
        self.in_proj = nn.Linear(d_model, 2 * self.d_inner, bias=False)
        self.conv1d, self.x_proj, self.dt_proj = branch_layers(self.d_inner, d_state, d_conv, self.dt_rank)
        self.A_log = nn.Parameter(a_log_init(self.d_inner, d_state))
        self.D = nn.Parameter(torch.ones(self.d_inner))
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=False)

    def _branches(self) -> list[Branch]:
        return [(self.conv1d, self.x_proj, self.dt_proj, self.A_log, self.D)]

    def forward(self, hidden: Tensor) -> Tensor:
        """hidden: (B, L, d_model) -> (B, L, d_model)."""
        x, z = self.in_proj(hidden).transpose(1, 2).chunk(2, dim=1)
        y = conv_and_scan(x, z, self._branches())
        return self.out_proj(y.transpose(1, 2))


class BiMambaMixer(MambaMixer):
    """Vim's bimamba "v2" mixer: shared in_proj/out_proj, a second S6 branch with its own conv1d_b,
    x_proj_b, dt_proj_b, A_b_log and D_b run on the flipped sequence.

    Combine: Vim-S (`..._div2`, `if_devide_out=True`) averages, out_proj((y_f + flip(y_b)) / 2); the
    flag `divide_out=False` gives the plain sum of other Vim variants. Vim zeroes dt_proj_b's bias at
    init (a side effect of its `_init_weights`); we give both branches Mamba's dt init instead.
    """

    def __init__(self, d_model: int, d_state: int = 16, d_conv: int = 4, expand: int = 2,
                 divide_out: bool = True) -> None:
        super().__init__(d_model, d_state, d_conv, expand)
        self.divide_out = divide_out
        self.conv1d_b, self.x_proj_b, self.dt_proj_b = branch_layers(self.d_inner, d_state, d_conv, self.dt_rank)
        self.A_b_log = nn.Parameter(a_log_init(self.d_inner, d_state))
        self.D_b = nn.Parameter(torch.ones(self.d_inner))

    def _branches(self) -> list[Branch]:
        return [(self.conv1d, self.x_proj, self.dt_proj, self.A_log, self.D),
                (self.conv1d_b, self.x_proj_b, self.dt_proj_b, self.A_b_log, self.D_b)]

    def forward(self, hidden: Tensor) -> Tensor:
        x, z = self.in_proj(hidden).transpose(1, 2).chunk(2, dim=1)
        y = conv_and_scan(torch.cat([x, x.flip(-1)], 1), None, self._branches())
        # Both directions are gated by SiLU(z) at the same position, so gating the combined output once
        # equals Vim's per-direction gate (with the backward z flipped), for half the gate work.
        y = (y[:, : self.d_inner] + y[:, self.d_inner:].flip(-1)) * F.silu(z.float())
        if self.divide_out:
            y = y / 2
        return self.out_proj(y.transpose(1, 2).to(hidden.dtype))


class Block(nn.Module):
    """mamba_ssm / Vim `Block`: Add -> RMSNorm -> Mixer, with the residual stream kept in fp32."""

    def __init__(self, dim: int, mixer: nn.Module, drop_path: float = 0.0) -> None:
        super().__init__()
        self.mixer = mixer
        self.norm = RMSNorm(dim)
        self.drop_path = DropPath(drop_path)

    def forward(self, hidden: Tensor, residual: Optional[Tensor]) -> tuple[Tensor, Tensor]:
        residual = hidden if residual is None else residual + self.drop_path(hidden)
        residual = residual.float()
        return self.mixer(self.norm(residual.to(self.norm.weight.dtype))), residual


def run_blocks(layers: nn.ModuleList, norm_f: RMSNorm, hidden: Tensor) -> Tensor:
    """The layer loop and final add + norm_f shared by Vim and the Mamba LM."""
    residual: Optional[Tensor] = None
    for layer in layers:
        hidden, residual = layer(hidden, residual)
    assert residual is not None, "run_blocks needs at least one layer"
    last_drop = layers[-1].drop_path
    return norm_f((residual + last_drop(hidden)).to(norm_f.weight.dtype))
