"""Diffusion over the per-agent action latent: the noise schedule and the DiT denoiser.

The latent `z [B, A, latent_dim]` is a compact code of each agent's *future* (`FutureEncoder`, from
the ground-truth future deltas, normalised by a LayerNorm without affine). A DDPM learns p(z | scene):
the denoiser's tokens are agents, each attending to its nearest predicted agents, conditioned by
adaLN-Zero on (step embedding + the agent's scene feature). Sampling is DDIM (eta = 0) in a few steps.

`NoiseSchedule` is apart from the network and holds no mutable state: `add_noise()` for training,
`timesteps()` and `step()` for the caller's sampling loop.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from model.config import ModelConfig
from model.encoder import Neighbours
from model.layers import MLP, LocalAttention, modulate, timestep_embedding


@dataclasses.dataclass(frozen=True)
class StepOutput:
    """Result of one reverse step.

    Attributes:
        prev_sample: x at t_prev, same shape as x_t.
        pred_original_sample: the predicted clean x0, same shape as x_t.
    """

    prev_sample: torch.Tensor
    pred_original_sample: torch.Tensor


class NoiseSchedule:
    """DDPM noise schedule (linear betas) with DDIM sampling; immutable after construction."""

    MAX_BETA = 0.5  # cap of any beta (keeps alpha_bar at the last step away from 0 for short schedules)

    def __init__(self, num_train_steps: int, beta_start: float = 1e-4, beta_end: float = 0.02) -> None:
        # betas given for 1000 steps, scaled to num_train_steps so the total noise stays comparable
        scale = 1000.0 / num_train_steps
        b0, b1 = min(beta_start * scale, self.MAX_BETA), min(beta_end * scale, self.MAX_BETA)
        betas = torch.linspace(b0, b1, num_train_steps, dtype=torch.float64)  # [T_train]
        self.num_train_steps = num_train_steps
        self._alphas_cumprod = torch.cumprod(1.0 - betas, 0)  # [T_train] f64, never mutated

    @staticmethod
    def from_config(cfg: ModelConfig) -> NoiseSchedule:
        return NoiseSchedule(cfg.diffusion_train_steps, cfg.beta_start, cfg.beta_end)

    def alpha_bar(self, t: torch.Tensor | int) -> torch.Tensor:
        """Cumulative product of alphas at step(s) t (t = -1 gives 1: the clean end)."""
        t = torch.as_tensor(t, dtype=torch.long)
        ab = self._alphas_cumprod[t.clamp(min=0).cpu()]
        return torch.where(t.cpu() < 0, torch.ones_like(ab), ab)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """q(x_t | x_0) with t [B] (one step per leading-axis entry): sqrt(ab) x0 + sqrt(1 - ab) noise."""
        ab = self.alpha_bar(t).to(device=x0.device, dtype=x0.dtype)  # [B]
        ab = ab.view(-1, *([1] * (x0.ndim - 1)))  # [B, 1, ...]
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise

    def timesteps(self, num_steps: int) -> list[int]:
        """Descending steps for a `num_steps` sampler ("trailing" spacing: starts at T_train - 1)."""
        if not 1 <= num_steps <= self.num_train_steps:
            raise ValueError(f"num_steps {num_steps} outside 1..{self.num_train_steps}")
        stride = self.num_train_steps / num_steps
        return [round(self.num_train_steps - i * stride) - 1 for i in range(num_steps)]

    def step(
        self,
        model_output: torch.Tensor,  # predicted noise, same shape as x_t
        t: int,
        t_prev: int,
        x_t: torch.Tensor,
        eta: float = 0.0,
        generator: torch.Generator | None = None,
        clip: float = 0.0,
    ) -> StepOutput:
        """One DDIM step from t to t_prev (t_prev = -1: to the clean sample). eta = 0: deterministic."""
        ab_t = float(self.alpha_bar(t))
        ab_prev = float(self.alpha_bar(t_prev))
        x0 = (x_t - (1 - ab_t) ** 0.5 * model_output) / ab_t**0.5
        if clip > 0:
            x0 = x0.clamp(-clip, clip)
        eps = (x_t - ab_t**0.5 * x0) / (1 - ab_t) ** 0.5  # re-derived so that clipping stays consistent
        sigma = eta * ((1 - ab_prev) / (1 - ab_t) * (1 - ab_t / ab_prev)) ** 0.5
        prev = ab_prev**0.5 * x0 + max(1 - ab_prev - sigma**2, 0.0) ** 0.5 * eps
        if sigma > 0:
            noise = torch.randn(x_t.shape, generator=generator, device=x_t.device, dtype=x_t.dtype)
            prev = prev + sigma * noise
        return StepOutput(prev_sample=prev, pred_original_sample=x0)


class FutureEncoder(nn.Module):
    """Ground-truth future deltas (agent frame, normalised, masked) -> z [B, A, latent_dim]."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.mlp = MLP(3 * cfg.t_future, 2 * cfg.d_model, cfg.latent_dim)
        self.norm = nn.LayerNorm(cfg.latent_dim, elementwise_affine=False)

    def forward(self, deltas: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        # deltas [B, A, T_f, 2], valid [B, A, T_f] -> [B, A, latent_dim]
        v = valid.to(deltas.dtype)[..., None]  # [B, A, T_f, 1]
        f = torch.cat([deltas * v, v], -1).flatten(2)  # [B, A, 3*T_f]
        return self.norm(self.mlp(f))  # [B, A, latent_dim]


class DiTBlock(nn.Module):
    """adaLN-Zero transformer block over agents (local attention to nearest predicted agents)."""

    def __init__(self, d: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.attn = LocalAttention(d, heads)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.mlp = MLP(d, int(d * mlp_ratio), d)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))

    def forward(
        self,
        x: torch.Tensor,  # [B, A, D]
        c: torch.Tensor,  # [B, A, D] conditioning
        nb: Neighbours,
        mask: torch.Tensor,  # [B or 1, A, Kd] the nearest Kd of nb's agents
        rel_kv: torch.Tensor | None = None,  # [B or 1, A, Kd, 2D] cached attn.rel_embed(rel)
    ) -> torch.Tensor:
        kd = mask.shape[-1]
        sh1, sc1, g1, sh2, sc2, g2 = self.adaLN_modulation(c).chunk(6, -1)  # [B, A, D] x6
        xm = modulate(self.norm1(x), sh1, sc1)  # [B, A, D]
        idx, rel = nb.agent_idx[..., :kd], nb.agent_rel[..., :kd, :]  # [B or 1, A, Kd], [.., Kd, R]
        x = x + g1 * self.attn(xm, xm, idx, mask, rel, rel_kv)  # [B, A, D]
        return x + g2 * self.mlp(modulate(self.norm2(x), sh2, sc2))  # [B, A, D]


class FinalLayer(nn.Module):
    """adaLN -> linear to the latent size."""

    def __init__(self, d: int, d_out: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(d, d_out)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN_modulation(c).chunk(2, -1)  # [B, A, D] x2
        return self.linear(modulate(self.norm(x), shift, scale))  # [B, A, Dz]


class Denoiser(nn.Module):
    """DiT over agents: predicts the noise in z_t given the step and each agent's scene feature."""

    FREQ_DIM = 64  # width of the sinusoidal step embedding

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.d_denoiser
        self.k = cfg.k_denoiser
        self.in_proj = nn.Linear(cfg.latent_dim, d)
        self.t_embedder = MLP(self.FREQ_DIM, d, d)
        self.cond_proj = nn.Linear(cfg.d_model, d)
        self.blocks = nn.ModuleList(DiTBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.n_dit_blocks))
        self.final = FinalLayer(d, cfg.latent_dim)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        # basic init: xavier-uniform linears, zero biases
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        # step embedding MLP: small normal init (as DiT)
        for m in self.t_embedder.net:
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
        # zero-out adaLN modulation: every block starts as the identity
        for block in self.blocks:
            nn.init.zeros_(block.adaLN_modulation[-1].weight)
            nn.init.zeros_(block.adaLN_modulation[-1].bias)
        # zero-out the output layer: the initial prediction is 0
        nn.init.zeros_(self.final.adaLN_modulation[-1].weight)
        nn.init.zeros_(self.final.adaLN_modulation[-1].bias)
        nn.init.zeros_(self.final.linear.weight)
        nn.init.zeros_(self.final.linear.bias)

    def forward(
        self,
        z_t: torch.Tensor,  # [B, A, Dz]
        t: torch.Tensor,  # [B] i64 diffusion step
        cond: torch.Tensor,  # [B, A, D] scene feature
        nb: Neighbours,
        rel_cache: list[torch.Tensor] | None = None,  # per block, from rel_embeddings(nb)
    ) -> torch.Tensor:
        mask = (nb.agent_mask & nb.agent_pred)[..., : self.k]  # [B or 1, A, Kd] nearest predicted
        x = self.in_proj(z_t)  # [B, A, D]
        temb = self.t_embedder(timestep_embedding(t, self.FREQ_DIM).to(x.dtype))  # [B, D]
        c = temb[:, None, :] + self.cond_proj(cond)  # [B, A, D]
        for i, block in enumerate(self.blocks):
            x = block(x, c, nb, mask, None if rel_cache is None else rel_cache[i])  # [B, A, D]
        return self.final(x, c)  # [B, A, Dz]

    def rel_embeddings(self, nb: Neighbours) -> list[torch.Tensor]:
        """Each block's geometry embedding [B or 1, A, Ka, 2D], computed once per sampling loop."""
        return [block.attn.rel_embed(nb.agent_rel[..., : self.k, :]) for block in self.blocks]
