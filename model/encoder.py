"""Scene encoder: Embedding Block, Other Agent Former, HD Map Former (paper, "Approach").

Every tensor here is batched (`B` leading) and already re-centred by `model.tsdit` (positions
relative to a per-scene reference point, in float32). Absolute positions never enter a token: agent
tokens see only pose features without position (cos/sin yaw, speed), size, type and motion history
differences; lane tokens see points relative to their own centroid; signal tokens see their states.
Where things are relative to each other enters through `layers.relative_features()` in every
attention (see `Neighbours`).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from model.config import ModelConfig
from model.layers import (
    MLP,
    AttentionBlock,
    KeyTree,
    gather_rows,
    knn_indices,
    relative_features,
)
from model.scene import (
    LANE_ATTR_DIM,
    LANE_ATTR_SPEED,
    LANE_ATTR_WIDTH,
    NUM_AGENT_TYPES,
    NUM_ROUTE_POINTS,
    NUM_SIGNAL_STATES,
    OWN_SIGNAL_UNKNOWN,
    ROUTE_AHEAD_M,
)

HIST_FEATS = 7  # per history step: dx, dy, dyaw, dspeed, offset x, offset y (agent frame), valid


@dataclasses.dataclass(frozen=True)
class Neighbours:
    """Who attends to whom, computed once per forward (geometry only, no parameters).

    Attributes:
        xy: [B, A, 2] f32, m, current position of each agent (re-centred scene frame).
        yaw: [B, A] f32, rad, current yaw.
        valid: [B, A] bool, agent valid at the current step.
        predicted: [B, A] bool, agent valid and predicted.
        agent_idx / agent_mask / agent_rel / agent_pred: [B, A, Ka] i64 / bool / [.., REL_DIM] f32 /
            bool: the nearest agents (itself included), whether each is valid, their relative
            geometry, whether each is predicted.
        lane_idx / lane_mask / lane_rel: [B, A, Kl] nearest lane pieces by centroid (Kl may be 0).
        signal_idx / signal_mask / signal_rel: [B, A, Ks] nearest signals (Ks may be 0).
    """

    xy: torch.Tensor  # [B, A, 2]
    yaw: torch.Tensor  # [B, A]
    valid: torch.Tensor  # [B, A]
    predicted: torch.Tensor  # [B, A]
    agent_idx: torch.Tensor  # [B, A, Ka]
    agent_mask: torch.Tensor  # [B, A, Ka]
    agent_rel: torch.Tensor  # [B, A, Ka, R]
    agent_pred: torch.Tensor  # [B, A, Ka]
    lane_idx: torch.Tensor  # [B, A, Kl]
    lane_mask: torch.Tensor  # [B, A, Kl]
    lane_rel: torch.Tensor  # [B, A, Kl, R]
    signal_idx: torch.Tensor  # [B, A, Ks]
    signal_mask: torch.Tensor  # [B, A, Ks]
    signal_rel: torch.Tensor  # [B, A, Ks, R]


@dataclasses.dataclass(frozen=True)
class MapEncoding:
    """What the encoder keeps of one static map, built once per `SceneTensors.map_key` (see
    `TSDiT.encode`): the lane pieces' geometry, a k-d tree over their centroids, and the keys and
    values every HD Map Former layer derives from the lane tokens. Lane tokens depend on a piece's
    points relative to its own centroid and on its attributes only, so they do not change with the
    agents or the re-centring.

    Attributes:
        centroid: [L, 2] f64, m, scene frame, centroid of each lane piece.
        direction: [L, 2] f32, unit direction first -> last valid point (0 if degenerate).
        valid: [L] bool, the piece has points.
        tree: k-d tree over the valid centroids (scene frame).
        lane_kv: per HD Map Former layer, [1, L, 2D] keys and values of every lane token.
    """

    centroid: torch.Tensor  # [L, 2] f64
    direction: torch.Tensor  # [L, 2] f32
    valid: torch.Tensor  # [L] bool
    tree: KeyTree
    lane_kv: tuple[torch.Tensor, ...]  # [1, L, 2D] each


def lane_geometry(lane_xy: torch.Tensor, lane_valid: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Centroid [B, L, 2], unit direction first->last valid point [B, L, 2] (0 if degenerate) and
    piece validity [B, L] of every lane piece (lane_xy [B, L, P, 2], lane_valid [B, L, P])."""
    w = lane_valid.to(lane_xy.dtype)[..., None]  # [B, L, P, 1]
    n = w.sum(2)  # [B, L, 1]
    centroid = (lane_xy * w).sum(2) / n.clamp(min=1)  # [B, L, 2]
    piece_valid = lane_valid.any(-1)  # [B, L]
    p = lane_valid.shape[-1]
    if p == 0:
        return centroid, torch.zeros_like(centroid), piece_valid
    first = lane_valid.int().argmax(-1)  # [B, L]
    last = p - 1 - lane_valid.flip(-1).int().argmax(-1)  # [B, L]
    start = torch.gather(lane_xy, 2, first[..., None, None].expand(*first.shape, 1, 2))[:, :, 0]  # [B, L, 2]
    end = torch.gather(lane_xy, 2, last[..., None, None].expand(*last.shape, 1, 2))[:, :, 0]  # [B, L, 2]
    d = end - start  # [B, L, 2]
    norm = d.norm(dim=-1, keepdim=True)  # [B, L, 1]
    direction = torch.where(norm > 1e-3, d / norm.clamp(min=1e-3), torch.zeros_like(d))  # [B, L, 2]
    return centroid, direction, piece_valid


def _union(idx: torch.Tensor, mask: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The keys some query names, over a batch: idx [B, Q, k] into n keys per scene, mask [B, Q, k] ->
    their flat indices (scene * n + key) [U], sorted, and idx into that list [B, Q, k] (masked: 0)."""
    flat = idx + torch.arange(idx.shape[0], device=idx.device)[:, None, None] * n  # [B, Q, k]
    uniq, inv = torch.unique(flat[mask], return_inverse=True)  # [U], [M]
    where = torch.zeros_like(flat)  # [B, Q, k]
    where[mask] = inv
    return uniq, where


SIGNAL_BEHIND_M = 1.0  # a stop line at most this far behind an agent's centre is still on its path (m)


def on_path(xy: torch.Tensor, yaw: torch.Tensor, key_xy: torch.Tensor, corridor_m: float) -> torch.Tensor:
    """Which keys [B, A, K, 2] lie on each agent's path (xy [B, A, 2], yaw [B, A]): at most `corridor_m`
    to either side of its heading line, and ahead of it or at most SIGNAL_BEHIND_M behind."""
    d = key_xy - xy[:, :, None, :]  # [B, A, K, 2]
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]  # [B, A, 1] x2
    along = c * d[..., 0] + s * d[..., 1]  # [B, A, K] m
    side = -s * d[..., 0] + c * d[..., 1]  # [B, A, K] m
    return (side.abs() <= corridor_m) & (along >= -SIGNAL_BEHIND_M)


def own_signal_only(idx: torch.Tensor, mask: torch.Tensor, own: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The nearest signals (idx, mask) [B, A, Ks] with each agent's own stop line `own` [B, A] put in
    their place: the agents given one (>= 0) see it alone, in the first place; those given
    OWN_SIGNAL_NONE see none; those given OWN_SIGNAL_UNKNOWN keep their nearest."""
    given = (own != OWN_SIGNAL_UNKNOWN)[..., None]  # [B, A, 1]
    first = torch.zeros_like(mask)
    first[..., 0] = True
    idx = torch.where(given & first, own.clamp(min=0)[..., None], idx)
    mask = torch.where(given, first & (own >= 0)[..., None], mask)
    return idx, mask


def build_neighbours(
    cfg: ModelConfig,
    agent_state: torch.Tensor,  # [B, A, T, 4] re-centred
    agent_valid: torch.Tensor,  # [B, A, T]
    predicted: torch.Tensor,  # [B, A]
    lane_centroid: torch.Tensor | None,  # [B, L, 2]
    lane_dir: torch.Tensor | None,  # [B, L, 2]
    lane_piece_valid: torch.Tensor | None,  # [B, L]
    signal_xy: torch.Tensor | None,  # [B, S, 2]
    signal_valid: torch.Tensor | None,  # [B, S]
    lane_knn: tuple[torch.Tensor, ...] | None = None,  # precomputed nearest lanes, see below
    signal_knn: tuple[torch.Tensor, torch.Tensor] | None = None,  # [B, A, Ks] x2, precomputed nearest signals
    agent_signal: torch.Tensor | None = None,  # [B, A] each agent's own stop line (`SceneTensors.agent_signal`)
) -> Neighbours:
    """Nearest agents, lanes and signals of every agent at the current step, with their geometry.

    With `cfg.own_signal` and `agent_signal` given, an agent given its own stop line attends to it
    alone (in the first of its Ks places, the others masked), one given OWN_SIGNAL_NONE to none, and
    one given OWN_SIGNAL_UNKNOWN to its nearest, as without it.

    `lane_knn`: the nearest lane pieces found already, (idx, mask) [B, A, Kl] x2, or with their
    centroids and directions gathered too, (idx, mask, xy [B, A, Kl, 2], dir [B, A, Kl, 2]) (then
    `lane_centroid` and `lane_dir` are not read: a cached map gathers only what the agents need)."""
    xy = agent_state[:, :, -1, :2]  # [B, A, 2]
    yaw = agent_state[:, :, -1, 2]  # [B, A]
    valid = agent_valid[:, :, -1]  # [B, A]
    pred = predicted & valid  # [B, A]
    s = cfg.rel_scale_m
    a_idx, a_mask = knn_indices(xy, valid, xy, valid, cfg.k_agents, cfg.knn_chunk)  # [B, A, Ka] x2
    a_xy = gather_rows(xy, a_idx)  # [B, A, Ka, 2]
    a_dir = gather_rows(torch.stack([torch.cos(yaw), torch.sin(yaw)], -1), a_idx)  # [B, A, Ka, 2]
    a_rel = relative_features(xy, yaw, a_xy, a_dir, s)  # [B, A, Ka, R]
    a_pred = gather_rows(pred, a_idx) & a_mask  # [B, A, Ka]

    def empty() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        z = torch.zeros(*xy.shape[:2], 0, dtype=torch.long, device=xy.device)  # [B, A, 0]
        return z, z.bool(), torch.zeros(*z.shape, a_rel.shape[-1], device=xy.device)

    if lane_knn is not None and len(lane_knn) == 4:
        l_idx, l_mask, near_xy, near_dir = lane_knn
        l_rel = relative_features(xy, yaw, near_xy, near_dir, s)  # [B, A, Kl, R]
    elif lane_centroid is not None:
        if lane_knn is None:
            lane_knn = knn_indices(xy, valid, lane_centroid, lane_piece_valid, cfg.k_lanes, cfg.knn_chunk)
        l_idx, l_mask = lane_knn
        l_rel = relative_features(xy, yaw, gather_rows(lane_centroid, l_idx), gather_rows(lane_dir, l_idx), s)
    else:
        l_idx, l_mask, l_rel = empty()
    if signal_xy is not None:
        if signal_knn is None:
            signal_knn = knn_indices(xy, valid, signal_xy, signal_valid, cfg.k_signals, cfg.knn_chunk)
        s_idx, s_mask = signal_knn
        if cfg.own_signal and agent_signal is not None and s_idx.shape[-1]:
            s_idx, s_mask = own_signal_only(s_idx, s_mask, agent_signal)
        s_xy = gather_rows(signal_xy, s_idx)  # [B, A, Ks, 2]
        if cfg.signal_corridor_m > 0:
            s_mask = s_mask & on_path(xy, yaw, s_xy, cfg.signal_corridor_m)  # [B, A, Ks]
        s_rel = relative_features(xy, yaw, s_xy, None, s)  # [B, A, Ks, R]
    else:
        s_idx, s_mask, s_rel = empty()
    return Neighbours(xy, yaw, valid, pred, a_idx, a_mask, a_rel, a_pred, l_idx, l_mask, l_rel,
                      s_idx, s_mask, s_rel)  # fmt: skip


def history_features(
    agent_state: torch.Tensor,  # [B, A, T, 4]
    agent_valid: torch.Tensor,  # [B, A, T]
    delta_scale: float,
    speed_scale: float,
) -> torch.Tensor:
    """Motion-history differences in each agent's current frame -> [B, A, T-1, HIST_FEATS], 0 where
    a step pair is missing."""
    cur = agent_state[:, :, -1]  # [B, A, 4]
    c, s = torch.cos(cur[..., 2])[..., None], torch.sin(cur[..., 2])[..., None]  # [B, A, 1] x2
    d = agent_state[:, :, 1:] - agent_state[:, :, :-1]  # [B, A, T-1, 4]
    off = agent_state[:, :, 1:, :2] - cur[:, :, None, :2]  # [B, A, T-1, 2]
    pair = (agent_valid[:, :, 1:] & agent_valid[:, :, :-1]).to(d.dtype)  # [B, A, T-1]
    here = agent_valid[:, :, 1:].to(d.dtype)  # [B, A, T-1]
    dx = (c * d[..., 0] + s * d[..., 1]) / delta_scale  # [B, A, T-1]
    dy = (-s * d[..., 0] + c * d[..., 1]) / delta_scale  # [B, A, T-1]
    dyaw = torch.atan2(torch.sin(d[..., 2]), torch.cos(d[..., 2]))  # [B, A, T-1] wrapped
    dspeed = d[..., 3] / speed_scale * 10.0  # [B, A, T-1]
    ox = (c * off[..., 0] + s * off[..., 1]) / (10 * delta_scale)  # [B, A, T-1]
    oy = (-s * off[..., 0] + c * off[..., 1]) / (10 * delta_scale)  # [B, A, T-1]
    f = torch.stack([dx * pair, dy * pair, dyaw * pair, dspeed * pair, ox * here, oy * here, pair], -1)
    return f  # [B, A, T-1, HIST_FEATS]


class EmbeddingBlock(nn.Module):
    """Pose embedding + feature embedding -> concat -> LayerNorm -> ReLU, plus a GRU over history."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.enabled = cfg.use_embedding_block
        n_pose, n_feat = 3, 2 + NUM_AGENT_TYPES
        if self.enabled:
            self.pose = MLP(n_pose, d, d // 2)
            self.feat = MLP(n_feat, d, d - d // 2)
            self.norm = nn.LayerNorm(d)
            self.temporal = nn.GRU(HIST_FEATS, d, batch_first=True)
            self.temporal_out = nn.Linear(d, d)
        else:
            self.linear = nn.Linear(n_pose + n_feat + HIST_FEATS * (cfg.t_history - 1), d)

    def forward(
        self,
        agent_state: torch.Tensor,  # [B, A, T, 4]
        agent_valid: torch.Tensor,  # [B, A, T]
        agent_size: torch.Tensor,  # [B, A, 2]
        agent_type: torch.Tensor,  # [B, A]
        delta_scale: float,
        speed_scale: float,
    ) -> torch.Tensor:
        b, a, t, _ = agent_state.shape
        cur = agent_state[:, :, -1]  # [B, A, 4]
        pose = torch.stack([torch.cos(cur[..., 2]), torch.sin(cur[..., 2]), cur[..., 3] / speed_scale], -1)
        onehot = nn.functional.one_hot(agent_type.clamp(0, NUM_AGENT_TYPES - 1), NUM_AGENT_TYPES)  # [B, A, 5]
        feat = torch.cat(
            [agent_size / agent_size.new_tensor([5.0, 2.0]), onehot.to(pose.dtype)], -1
        )  # [B, A, 7]
        hist = history_features(agent_state, agent_valid, delta_scale, speed_scale)  # [B, A, T-1, F]
        if not self.enabled:
            return self.linear(
                torch.cat([pose, feat, hist.reshape(b, a, (t - 1) * HIST_FEATS)], -1)
            )  # [B, A, D]
        x = torch.relu(self.norm(torch.cat([self.pose(pose), self.feat(feat)], -1)))  # [B, A, D]
        if b * a == 0:
            return x  # [B, 0, D]
        _, h = self.temporal(hist.reshape(b * a, t - 1, HIST_FEATS))  # h: [1, B*A, D]
        return x + self.temporal_out(h[0].view(b, a, x.shape[-1]))  # [B, A, D]


class RouteEncoder(nn.Module):
    """Each agent's route ahead (`SceneTensors.agent_route`) -> one vector added to its token: the
    points in the agent's current frame, each divided by its distance ahead (a straight route gives
    about (1, 0) at every point), with their validity, through an MLP. The points keep their order
    (a route is read as a sequence, not a set). The last layer starts at zero."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.mlp = MLP(3 * NUM_ROUTE_POINTS, cfg.d_model, cfg.d_model)
        nn.init.zeros_(self.mlp.net[-1].weight)
        nn.init.zeros_(self.mlp.net[-1].bias)
        self.register_buffer("scale", torch.tensor(ROUTE_AHEAD_M) + 5.0, persistent=False)  # [R] m

    def forward(
        self,
        route_xy: torch.Tensor,  # [B, A, R, 2] re-centred scene frame
        route_valid: torch.Tensor,  # [B, A, R]
        xy: torch.Tensor,  # [B, A, 2] each agent's current position (re-centred)
        yaw: torch.Tensor,  # [B, A]
        reads: torch.Tensor,  # [B, A] bool, the agents that read their route
    ) -> torch.Tensor:
        d = route_xy - xy[:, :, None]  # [B, A, R, 2]
        c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]  # [B, A, 1] x2
        ok = route_valid & reads[..., None]  # [B, A, R]
        w = ok.to(d.dtype)
        fx = (c * d[..., 0] + s * d[..., 1]) / self.scale * w  # [B, A, R]
        fy = (-s * d[..., 0] + c * d[..., 1]) / self.scale * w  # [B, A, R]
        f = torch.stack([fx, fy, w], -1).flatten(2)  # [B, A, 3R]
        return self.mlp(f) * ok.any(-1, keepdim=True).to(d.dtype)  # [B, A, D] (0: no route read)


class LaneEncoder(nn.Module):
    """PointNet-style polyline encoder: points relative to the piece's centroid -> MLP -> masked max
    over P, with the lane attributes -> one token per lane piece."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        dp = cfg.d_lane_point
        self.point = MLP(3, dp, dp)
        self.out = MLP(dp + LANE_ATTR_DIM, cfg.d_model, cfg.d_model)

    def forward(
        self,
        lane_xy: torch.Tensor,  # [U, P, 2]
        lane_valid: torch.Tensor,  # [U, P]
        lane_attr: torch.Tensor,  # [U, LANE_ATTR_DIM]
        centroid: torch.Tensor,  # [U, 2]
    ) -> torch.Tensor:
        rel = (lane_xy - centroid[:, None]) / 10.0  # [U, P, 2]
        pts = torch.cat([rel, lane_valid[..., None].to(rel.dtype)], -1)  # [U, P, 3]
        f = self.point(pts)  # [U, P, dp]
        f = f.masked_fill(~lane_valid[..., None], torch.finfo(f.dtype).min).amax(1)  # [U, dp]
        f = torch.where(lane_valid.any(-1, keepdim=True), f, torch.zeros_like(f))  # [U, dp]
        scale = torch.ones(LANE_ATTR_DIM, dtype=lane_attr.dtype, device=lane_attr.device)  # [Dl]
        scale[LANE_ATTR_SPEED], scale[LANE_ATTR_WIDTH] = 30.0, 4.0
        return self.out(torch.cat([f, lane_attr / scale], -1))  # [U, D]


class SignalEncoder(nn.Module):
    """Signal token: one-hot state over the history -> MLP (position enters as relative geometry)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.mlp = MLP(NUM_SIGNAL_STATES * cfg.t_history, cfg.d_model, cfg.d_model)

    def forward(self, signal_state: torch.Tensor) -> torch.Tensor:  # [B, S, T] -> [B, S, D]
        b, s, t = signal_state.shape
        onehot = nn.functional.one_hot(signal_state.clamp(0, NUM_SIGNAL_STATES - 1), NUM_SIGNAL_STATES)
        return self.mlp(onehot.float().reshape(b, s, t * NUM_SIGNAL_STATES))  # [B, S, D]


class OtherAgentFormer(nn.Module):
    """Self-attention over predicted neighbours, then cross-attention to the other (non-predicted)
    neighbours, residual; both over each agent's k nearest agents."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.self_blocks = nn.ModuleList(
            AttentionBlock(cfg.d_model, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.n_agent_layers)
        )
        self.cross_blocks = nn.ModuleList(
            AttentionBlock(cfg.d_model, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.n_agent_layers)
        )

    def forward(self, x: torch.Tensor, nb: Neighbours) -> torch.Tensor:  # [B, A, D] -> [B, A, D]
        m_pred = nb.agent_mask & nb.agent_pred  # [B, A, Ka]
        m_other = nb.agent_mask & ~nb.agent_pred  # [B, A, Ka]
        for sa, ca in zip(self.self_blocks, self.cross_blocks):
            x = sa(x, x, nb.agent_idx, m_pred, nb.agent_rel)  # [B, A, D]
            x = ca(x, x, nb.agent_idx, m_other, nb.agent_rel)  # [B, A, D]
        return x


class MapFormer(nn.Module):
    """Agent self-attention, cross-attention to lane tokens and to signal tokens, output projection,
    residual."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d, h, r, n = cfg.d_model, cfg.heads, cfg.mlp_ratio, cfg.n_map_layers
        self.lanes = LaneEncoder(cfg)
        self.signals = SignalEncoder(cfg)
        self.self_blocks = nn.ModuleList(AttentionBlock(d, h, r) for _ in range(n))
        self.lane_blocks = nn.ModuleList(AttentionBlock(d, h, r) for _ in range(n))
        self.signal_blocks = nn.ModuleList(AttentionBlock(d, h, r) for _ in range(n))
        self.out_norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, d)

    def lane_tokens(
        self,
        lane_xy: torch.Tensor,  # [B, L, P, 2]
        lane_valid: torch.Tensor,  # [B, L, P]
        lane_attr: torch.Tensor,  # [B, L, Dl]
        centroid: torch.Tensor,  # [B, L, 2]
        nb: Neighbours,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Encode only the lane pieces some agent attends to (their union) -> tokens [1, U, D] and
        indices [B, A, Kl] into them (masked slots point at token 0)."""
        b, lanes, p, _ = lane_xy.shape
        uniq, where = _union(nb.lane_idx, nb.lane_mask, lanes)  # [U], [B, A, Kl]
        if uniq.numel() == 0:
            return lane_xy.new_zeros(1, 1, self.out.in_features), where
        tok = self.lanes(
            lane_xy.reshape(b * lanes, p, 2)[uniq],
            lane_valid.reshape(b * lanes, p)[uniq],
            lane_attr.reshape(b * lanes, lane_attr.shape[-1])[uniq],
            centroid.reshape(b * lanes, 2)[uniq],
        )  # [U, D]
        return tok[None], where  # [1, U, D], [B, A, Kl]

    def signal_tokens(self, signal_state: torch.Tensor, nb: Neighbours) -> tuple[torch.Tensor, torch.Tensor]:
        """Encode only the signals some agent attends to (their union; a network has thousands) ->
        tokens [1, U, D] and indices [B, A, Ks] into them (masked slots point at token 0)."""
        b, n, t = signal_state.shape  # [B, S, T]
        uniq, where = _union(nb.signal_idx, nb.signal_mask, n)  # [U], [B, A, Ks]
        if uniq.numel() == 0:
            return torch.zeros(1, 1, self.out.in_features, device=signal_state.device), where
        return self.signals(signal_state.reshape(1, b * n, t)[:, uniq]), where  # [1, U, D], [B, A, Ks]

    def encode_map(self, lane_xy: torch.Tensor, lane_valid: torch.Tensor, lane_attr: torch.Tensor) -> MapEncoding:
        """MapEncoding of one scene's lanes (lane_xy [L, P, 2] scene frame, lane_valid [L, P],
        lane_attr [L, Dl])."""
        xy64 = lane_xy.to(torch.float64)[None]  # [1, L, P, 2]
        centroid, direction, valid = lane_geometry(xy64, lane_valid[None])  # [1, L, 2] f64, .., [1, L]
        rel = (xy64[0] - centroid[0][:, None]).float()  # [L, P, 2] points relative to their centroid
        tok = self.lanes(rel, lane_valid, lane_attr, torch.zeros_like(rel[:, 0]))  # [L, D]
        tree = KeyTree.build(centroid[0].cpu().numpy(), valid[0].cpu().numpy())
        lane_kv = tuple(block.token_kv(tok[None]) for block in self.lane_blocks)  # [1, L, 2D] each
        return MapEncoding(centroid[0], direction[0].float(), valid[0], tree, lane_kv)

    def forward(
        self,
        x: torch.Tensor,  # [B, A, D]
        lane_tok: torch.Tensor | None,  # [1, U, D] (None with lane_kv)
        lane_where: torch.Tensor,  # [B, A, Kl] indices into lane_tok (into the map's lanes with lane_kv)
        signal_tok: torch.Tensor,  # [1, U, D] (`signal_tokens`)
        signal_where: torch.Tensor,  # [B, A, Ks] indices into signal_tok
        nb: Neighbours,
        lane_kv: tuple[torch.Tensor, ...] | None = None,  # MapEncoding.lane_kv
    ) -> torch.Tensor:
        for i, (sa, la, ga) in enumerate(zip(self.self_blocks, self.lane_blocks, self.signal_blocks)):
            x = sa(x, x, nb.agent_idx, nb.agent_mask, nb.agent_rel)  # [B, A, D]
            kv = lane_kv[i] if lane_kv is not None else None
            x = la(x, lane_tok, lane_where, nb.lane_mask, nb.lane_rel, kv)  # [B, A, D]
            x = ga(x, signal_tok, signal_where, nb.signal_mask, nb.signal_rel)  # [B, A, D]
        return x + self.out(self.out_norm(x))  # [B, A, D]


class SceneEncoder(nn.Module):
    """Embedding Block -> Other Agent Former -> HD Map Former -> LayerNorm: one feature per agent."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.embed = EmbeddingBlock(cfg)
        self.route = RouteEncoder(cfg) if cfg.route_ahead else None
        self.agent_former = OtherAgentFormer(cfg) if cfg.use_other_agent_former else None
        self.map_former = MapFormer(cfg) if cfg.use_map_former else None
        self.norm = nn.LayerNorm(cfg.d_model)

    def forward(
        self,
        agent_state: torch.Tensor,  # [B, A, T, 4] re-centred
        agent_valid: torch.Tensor,  # [B, A, T]
        agent_size: torch.Tensor,  # [B, A, 2]
        agent_type: torch.Tensor,  # [B, A]
        lane_xy: torch.Tensor,  # [B, L, P, 2] re-centred
        lane_valid: torch.Tensor,  # [B, L, P]
        lane_attr: torch.Tensor,  # [B, L, Dl]
        lane_centroid: torch.Tensor | None,  # [B, L, 2]
        signal_state: torch.Tensor,  # [B, S, T]
        nb: Neighbours,
        delta_scale: float,
        speed_scale: float,
        map_enc: MapEncoding | None = None,
        route: tuple[torch.Tensor, torch.Tensor] | None = None,  # agent_route [B, A, R, 2] re-centred, its valid
    ) -> torch.Tensor:
        x = self.embed(
            agent_state, agent_valid, agent_size, agent_type, delta_scale, speed_scale
        )  # [B, A, D]
        if self.route is not None and route is not None:
            x = x + self.route(route[0], route[1], nb.xy, nb.yaw, nb.predicted)  # [B, A, D]
        if self.agent_former is not None:
            x = self.agent_former(x, nb)  # [B, A, D]
        if self.map_former is not None:
            sig_tok, sig_where = self.map_former.signal_tokens(signal_state, nb)  # [1, U, D], [B, A, Ks]
            if map_enc is not None:  # the map's lane keys and values, encoded once
                x = self.map_former(x, None, nb.lane_idx, sig_tok, sig_where, nb, map_enc.lane_kv)  # [B, A, D]
            else:
                lane_tok, where = self.map_former.lane_tokens(lane_xy, lane_valid, lane_attr, lane_centroid, nb)
                x = self.map_former(x, lane_tok, where, sig_tok, sig_where, nb)  # [B, A, D]
        return self.norm(x)  # [B, A, D]
