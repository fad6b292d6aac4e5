"""An honest agent-centric baseline for the benchmark: one forward pass per predicted agent.

For each predicted agent, its k nearest agents, lane pieces and signals are cut out of the scene and
moved into that agent's own frame (translated to its position, rotated so that it faces +x); the same
model predicts just that agent; the result is moved back into the scene frame. Cost grows with the
number of predicted agents times the cost of one small scene: what a world-centric model saves.
"""

from __future__ import annotations

import math

import torch

from model.encoder import lane_geometry
from model.scene import SceneTensors, Trajectories
from model.tsdit import TSDiT


def _nearest(d: torch.Tensor, valid: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k smallest d [N] among valid [N], nearest first."""
    d = d.masked_fill(~valid, math.inf)  # [N]
    n = int(valid.sum())
    return d.topk(min(k, n), largest=False).indices  # [k']


def _to_frame(xy: torch.Tensor, p0: torch.Tensor, c: float, s: float) -> torch.Tensor:
    """Scene frame -> agent frame (float64 inside): R(-yaw) (xy - p0)."""
    d = xy.to(torch.float64) - p0  # [..., 2]
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1).float()


def agent_centric_generate(
    model: TSDiT, scene: SceneTensors, generator: torch.Generator | None = None
) -> Trajectories:
    """One sample per predicted agent, each from its own agent-centric forward pass -> Trajectories
    with K = 1 in the scene frame (non-predicted agents invalid). `scene` is unbatched."""
    if scene.batched:
        raise ValueError("agent_centric_generate: expected an unbatched scene")
    cfg = model.cfg
    a, t_f = scene.num_agents, cfg.t_future
    xy = torch.full((1, a, t_f, 2), math.nan)  # [1, A, T_f, 2]
    yaw = torch.full((1, a, t_f), math.nan)  # [1, A, T_f]
    speed = torch.full((1, a, t_f), math.nan)  # [1, A, T_f]
    valid = torch.zeros((1, a, t_f), dtype=torch.bool)  # [1, A, T_f]
    scene = scene.to("cpu")
    cur = scene.agent_state[:, -1]  # [A, 4]
    cur_valid = scene.agent_valid[:, -1]  # [A]
    centroid, _, piece_valid = lane_geometry(scene.lane_xy[None], scene.lane_valid[None])
    centroid, piece_valid = centroid[0], piece_valid[0]  # [L, 2], [L]
    for i in torch.nonzero(scene.predicted & cur_valid).flatten().tolist():
        p0 = cur[i, :2].to(torch.float64)  # [2]
        yaw0 = float(cur[i, 2])
        c, s = math.cos(yaw0), math.sin(yaw0)
        ag = _nearest((cur[:, :2] - cur[i, :2]).norm(dim=-1), cur_valid, cfg.k_agents)  # [Ka]
        ag = torch.cat([torch.tensor([i]), ag[ag != i]])  # [Ka] the agent first
        ln = _nearest((centroid - cur[i, :2]).norm(dim=-1), piece_valid, cfg.k_lanes)  # [Kl]
        sg = _nearest((scene.signal_xy - cur[i, :2]).norm(dim=-1), scene.signal_valid, cfg.k_signals)  # [Ks]
        state = scene.agent_state[ag].clone()  # [Ka, T_h, 4]
        state[..., :2] = _to_frame(state[..., :2], p0, c, s)
        state[..., 2] = torch.atan2(torch.sin(state[..., 2] - yaw0), torch.cos(state[..., 2] - yaw0))
        sub = SceneTensors(
            agent_state=state,
            agent_valid=scene.agent_valid[ag],
            agent_size=scene.agent_size[ag],
            agent_type=scene.agent_type[ag],
            predicted=torch.arange(len(ag)) == 0,
            lane_xy=_to_frame(scene.lane_xy[ln], p0, c, s),
            lane_valid=scene.lane_valid[ln],
            lane_attr=scene.lane_attr[ln],
            signal_xy=_to_frame(scene.signal_xy[sg], p0, c, s),
            signal_state=scene.signal_state[sg],
            signal_valid=scene.signal_valid[sg],
            origin=scene.origin + p0,  # translated; the sub-scene's frame is also rotated by yaw0
            dt=scene.dt,
        )
        out = model.generate(sub, num_samples=1, generator=generator)
        loc = out.xy[0, 0].cpu().to(torch.float64)  # [T_f, 2] agent frame
        back = torch.stack([c * loc[:, 0] - s * loc[:, 1], s * loc[:, 0] + c * loc[:, 1]], -1) + p0
        xy[0, i] = back.float()
        y = out.yaw[0, 0].cpu() + yaw0  # [T_f]
        yaw[0, i] = torch.atan2(torch.sin(y), torch.cos(y))
        speed[0, i] = out.speed[0, 0].cpu()
        valid[0, i] = out.valid[0, 0].cpu()
    return Trajectories(xy=xy, yaw=yaw, speed=speed, valid=valid, dt=scene.dt)
