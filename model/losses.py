"""Training losses (paper, "Training"): diffusion MSE, time-weighted ADE, FDE, Huber to the virtual
trajectory. Every loss takes explicit masks; padded agents, non-predicted agents and missing future
steps never contribute. Each returns a scalar (0 when nothing is valid)."""

from __future__ import annotations

import torch


def _safe_div(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    return num / den.clamp(min=1e-9)  # den = 0 only where num = 0: gives 0


def diffusion_mse(
    pred_noise: torch.Tensor, noise: torch.Tensor, agent_mask: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean squared error of the predicted noise over masked agents (pred/noise [B, A, Dz], mask [B, A]),
    optionally weighted per agent [B, A] (a weighted score match: the prior learns the reweighted data)."""
    m = agent_mask.to(pred_noise.dtype)  # [B, A]
    if weight is not None:
        m = m * weight.to(m.dtype)
    se = ((pred_noise - noise) ** 2).mean(-1)  # [B, A]
    return _safe_div((se * m).sum(), m.sum())


def time_weights(t_future: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Per-step ADE weights [T_f], from 2 (first step) down to 1 (last): near steps count more."""
    return 2.0 - torch.arange(t_future, device=device, dtype=torch.float32) / max(t_future - 1, 1)


def _agent_weight(valid: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """valid [B, A, T_f] as floats, times the optional per-agent weight [B, A]."""
    v = valid.to(torch.float32)
    return v if weight is None else v * weight[..., None].to(v.dtype)


def weighted_ade(
    pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """Time-weighted mean displacement (m): pred/gt [B, A, T_f, 2], valid [B, A, T_f] (step and agent),
    optional per-agent weight [B, A] (the mean is over the weights, so the scale stays metres)."""
    w = time_weights(pred.shape[-2], pred.device) * _agent_weight(valid, weight)  # [B, A, T_f]
    dist = torch.sqrt(((pred - gt) ** 2).sum(-1) + 1e-12)  # [B, A, T_f]
    return _safe_div((dist * w).sum(), w.sum())


def final_index(valid: torch.Tensor) -> torch.Tensor:
    """Index of the last valid step [B, A] (0 where none) of valid [B, A, T_f]."""
    t = valid.shape[-1]
    steps = torch.arange(t, device=valid.device).expand_as(valid)  # [B, A, T_f]
    return torch.where(valid, steps, torch.zeros_like(steps)).amax(-1)  # [B, A]


def fde(
    pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """Displacement (m) at each agent's last valid future step, mean over agents with any valid step
    (weighted by the optional per-agent weight [B, A])."""
    last = final_index(valid)[..., None, None].expand(*valid.shape[:2], 1, 2)  # [B, A, 1, 2]
    d = torch.sqrt(((pred.gather(2, last) - gt.gather(2, last)) ** 2).sum(-1)[..., 0] + 1e-12)  # [B, A]
    m = valid.any(-1).to(pred.dtype)  # [B, A]
    if weight is not None:
        m = m * weight.to(m.dtype)
    return _safe_div((d * m).sum(), m.sum())


def virtual_trajectory(gt: torch.Tensor, valid: torch.Tensor, ridge: float = 1e-6) -> torch.Tensor:
    """Least-squares cubic polynomial in time through each agent's valid future points -> [B, A, T_f, 2].

    Agents with fewer than 4 valid steps get their ground truth back (where valid)."""
    t_f = gt.shape[-2]
    tau = torch.linspace(0.0, 1.0, t_f, device=gt.device, dtype=torch.float64)  # [T_f]
    vand = torch.stack([tau**0, tau, tau**2, tau**3], -1)  # [T_f, 4]
    w = valid.to(torch.float64)  # [B, A, T_f]
    gram = torch.einsum("tp,bat,tq->bapq", vand, w, vand) + ridge * torch.eye(
        4, dtype=torch.float64, device=gt.device
    )
    rhs = torch.einsum("tp,bat,batc->bapc", vand, w, gt.to(torch.float64))  # [B, A, 4, 2]
    coef = torch.linalg.solve(gram, rhs)  # [B, A, 4, 2]
    fit = torch.einsum("tp,bapc->batc", vand, coef).to(gt.dtype)  # [B, A, T_f, 2]
    enough = (valid.sum(-1) >= 4)[..., None, None]  # [B, A, 1, 1]
    return torch.where(enough, fit, gt)


def virtual_huber(
    pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, delta: float, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """Huber loss (m) between the prediction and the virtual trajectory of the ground truth (optional
    per-agent weight [B, A])."""
    virt = virtual_trajectory(gt, valid).detach()  # [B, A, T_f, 2]
    dist = torch.sqrt(((pred - virt) ** 2).sum(-1) + 1e-12)  # [B, A, T_f]
    hub = torch.where(dist < delta, 0.5 * dist**2 / delta, dist - 0.5 * delta)  # [B, A, T_f]
    m = _agent_weight(valid, weight)  # [B, A, T_f]
    return _safe_div((hub * m).sum(), m.sum())


def start_weights(
    speed: torch.Tensor, cur: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
    w_standing: float, w_start: float, standing_mps: float, start_m: float,
) -> torch.Tensor | None:
    """Per-agent loss weights [B, A] that make standing agents (speed [B, A] < standing_mps) count
    `w_standing` times, and those of them whose ground truth (gt [B, A, T_f, 2], valid [B, A, T_f])
    ends more than `start_m` from the current position cur [B, A, 2] a further `w_start` times.
    None when both weights are 1 (the plain losses).

    Why: in recorded traffic few standing vehicles move off within a window, and the model
    under-predicts the start (held-out windows: 2.6 m at 3 s against 6.6 m), which in closed loop
    leaves stopped vehicles standing. Measured: fine-tuning the bundled checkpoint 1,000 steps with
    w_start = 4 (or w_standing = 4) changed neither that figure nor the closed-loop grid speed; the
    weights stay as an option for experiments, off by default."""
    if w_standing == 1.0 and w_start == 1.0:
        return None
    standing = speed < standing_mps  # [B, A]
    last = final_index(valid)[..., None, None].expand(*valid.shape[:2], 1, 2)  # [B, A, 1, 2]
    moved = torch.linalg.norm(gt.gather(2, last)[:, :, 0] - cur, dim=-1) > start_m  # [B, A]
    w = torch.where(standing, torch.full_like(speed, w_standing), torch.ones_like(speed))  # [B, A]
    return torch.where(standing & moved & valid.any(-1), w * w_start, w)
