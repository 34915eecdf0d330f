"""Selective scan (the S6 recurrence of Mamba): the exact reference path.

`selective_scan_ref` keeps mamba_ssm's `selective_scan_ref` semantics (dt bias, softplus, D skip, z gate,
fp32 state) so that it can serve as the correctness oracle of every faster path.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor


def _expand_bc(x: Tensor, batch: int, dim: int, length: int) -> Tensor:
    """B or C as (batch, dim, N, L) float32, from (D, N), (B, N, L) or (B, G, N, L)."""
    if x.dim() == 2:  # time-invariant (D, N)
        return x.float()[None, :, :, None].expand(batch, dim, x.shape[1], length)
    if x.dim() == 3:  # (B, N, L), shared by all channels
        return x.float()[:, None].expand(batch, dim, x.shape[1], length)
    groups = x.shape[1]  # (B, G, N, L): channel d uses group d // (D // G)
    return x.float().repeat_interleave(dim // groups, dim=1)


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
    """Sequential reference. u, delta, z: (B, D, L); A: (D, N); B, C: (B, N, L) or (B, G, N, L)."""
    dtype_in = u.dtype
    u = u.float()
    delta = delta.float()
    if delta_bias is not None:
        delta = delta + delta_bias[..., None].float()
    if delta_softplus:
        delta = F.softplus(delta)
    batch, dim, length = u.shape
    n_state = A.shape[1]
    Bx = _expand_bc(B, batch, dim, length)
    Cx = _expand_bc(C, batch, dim, length)
    delta_a = torch.exp(torch.einsum("bdl,dn->bdln", delta, A.float()))
    delta_b_u = torch.einsum("bdl,bdnl,bdl->bdln", delta, Bx, u)
    state = u.new_zeros((batch, dim, n_state))
    ys = []
    for i in range(length):
        state = delta_a[:, :, i] * state + delta_b_u[:, :, i]
        ys.append(torch.einsum("bdn,bdn->bd", state, Cx[:, :, :, i]))
    y = torch.stack(ys, dim=2)
    out = y if D is None else y + u * D.float()[:, None]
    if z is not None:
        out = out * F.silu(z.float())
    return out.to(dtype_in)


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
    """The scan every model block calls; dispatches to the fastest available path."""
    return selective_scan_ref(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
