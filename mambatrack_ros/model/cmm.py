"""CMM, the cross-modal Mamba network, exactly as the paper's equations.

    H_x' = H_x * H_t;   H_vl = [H_x'; H_z];   H_v = [H_x; H_z]
    h_m = Linear_m(Norm_m(H_m));   y_m = SSM(SiLU(Conv1d(h_m)));   z_m = y_m * SiLU(h_v)   (m in {v, vl})
    out = Linear(z_v + z_vl) + H_v

Search tokens come first, so the head reads the first Nx tokens. The paper leaves Norm unnamed; we use
RMSNorm like every other Mamba block here. Both branches (v and vl) run as ONE scan call with 2 groups,
and the SiLU(h_v) gate is the scan's z input. With no language (H_t = None) H_t = 1, i.e. H_vl = H_v.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor, nn

from .mamba import RMSNorm, a_log_init, branch_layers, conv_and_scan, dt_rank_for
from .presets import ModelConfig


class CrossModalMamba(nn.Module):
    """Fuses the visual tokens with the language feature; its sizes are the config's ``embed_dim``,
    ``cmm_d_state``, ``cmm_expand`` and ``d_conv``.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        dim, d_state, d_conv = config.embed_dim, config.cmm_d_state, config.d_conv
        self.d_inner = config.cmm_expand * dim
        rank = dt_rank_for(dim)
        self.norm_v, self.norm_vl = RMSNorm(dim), RMSNorm(dim)
        self.in_proj_v = nn.Linear(dim, self.d_inner, bias=False)
        self.in_proj_vl = nn.Linear(dim, self.d_inner, bias=False)
        self.conv1d_v, self.x_proj_v, self.dt_proj_v = branch_layers(self.d_inner, d_state, d_conv, rank)
        self.conv1d_vl, self.x_proj_vl, self.dt_proj_vl = branch_layers(self.d_inner, d_state, d_conv, rank)
        self.A_log_v = nn.Parameter(a_log_init(self.d_inner, d_state))
        self.A_log_vl = nn.Parameter(a_log_init(self.d_inner, d_state))
        self.D_v = nn.Parameter(torch.ones(self.d_inner))
        self.D_vl = nn.Parameter(torch.ones(self.d_inner))
        self.out_proj = nn.Linear(self.d_inner, dim, bias=False)

    def forward(self, h_x: Tensor, h_z: Tensor, text_feat: Optional[Tensor] = None) -> Tensor:
        """h_x (B, Nx, C), h_z (B, Nz, C), text_feat (B, C) or None -> fused [H_x~; H_z~] (B, Nx+Nz, C)."""
        h_v = torch.cat([h_x, h_z], dim=1)
        h_vl = h_v if text_feat is None else torch.cat([h_x * text_feat[:, None, :], h_z], dim=1)
        f_v = self.in_proj_v(self.norm_v(h_v)).transpose(1, 2)
        f_vl = self.in_proj_vl(self.norm_vl(h_vl)).transpose(1, 2)
        branches = [(self.conv1d_v, self.x_proj_v, self.dt_proj_v, self.A_log_v, self.D_v),
                    (self.conv1d_vl, self.x_proj_vl, self.dt_proj_vl, self.A_log_vl, self.D_vl)]
        y = conv_and_scan(torch.cat([f_v, f_vl], 1), torch.cat([f_v, f_v], 1), branches)
        z = y[:, : self.d_inner] + y[:, self.d_inner:]
        return self.out_proj(z.transpose(1, 2).to(h_v.dtype)) + h_v
