"""Trajectory decoder: per-agent scene feature + action latent -> T_f per-step displacements.

The decoder predicts displacements in each agent's *current heading frame*, divided by the
normalisation statistic `delta_scale_m`; `model.tsdit` rotates them back, integrates them
(current position + cumulative sum) and derives heading and speed.
"""

from __future__ import annotations

import torch
from torch import nn

from model.config import ModelConfig
from model.encoder import Neighbours
from model.layers import MLP, AttentionBlock


class TrajectoryDecoder(nn.Module):
    """Fuse (h, z) -> optional self-attention over nearest agents -> MLP to [T_f, 2] deltas."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.t_future = cfg.t_future
        self.fuse = nn.Linear(d + cfg.latent_dim, d)
        n = cfg.n_decoder_layers if cfg.use_decoder_attention else 0
        self.blocks = nn.ModuleList(AttentionBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(n))
        self.norm = nn.LayerNorm(d)
        self.head = MLP(d, 2 * d, 2 * cfg.t_future)
        if cfg.residual_cv:  # start as constant velocity: the residual head outputs zero
            nn.init.zeros_(self.head.net[-1].weight)
            nn.init.zeros_(self.head.net[-1].bias)

    def forward(self, h: torch.Tensor, z: torch.Tensor, nb: Neighbours) -> torch.Tensor:
        # h [B, A, D], z [B, A, Dz] -> normalised deltas [B, A, T_f, 2] in each agent's frame
        b, a, _ = h.shape
        x = self.fuse(torch.cat([h, z.to(h.dtype)], -1))  # [B, A, D]
        for block in self.blocks:
            x = block(x, x, nb.agent_idx, nb.agent_mask, nb.agent_rel)  # [B, A, D]
        return self.head(self.norm(x)).view(b, a, self.t_future, 2)  # [B, A, T_f, 2]
