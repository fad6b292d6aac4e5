"""TSDiT assembled: encoder -> (diffusion over the action latent) -> trajectory decoder.

Public entry points: `TSDiT.loss()` (training, teacher-forced latent) and `TSDiT.generate()` (the one
inference entry; `generate(model, scene, ...)` is a thin wrapper).

Frames: inputs are re-centred on a per-scene reference point (mean current position of the valid
agents, computed in float64) before anything else, and outputs shifted back; with relative geometry in
every attention, translating a whole scene translates the output and nothing else.
"""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import torch
from torch import nn

from model import losses
from model.config import ModelConfig, NormStats
from model.decoder import TrajectoryDecoder
from model.diffusion import Denoiser, FutureEncoder, NoiseSchedule
from model.encoder import MapEncoding, Neighbours, SceneEncoder, build_neighbours, lane_geometry
from model.layers import KeyTree
from model.scene import FutureTensors, SceneTensors, Trajectories

STILL_M = 1e-3  # a step shorter than this keeps the previous heading (m)
NOISE_BLOCK = 256  # agents per block of start noise (see agent_noise)
MAP_CACHE_SIZE = 4  # maps whose MapEncoding generate() keeps (see SceneTensors.map_key)


def agent_noise(
    num_agents: int, num_samples: int, dim: int, generator: torch.Generator | None, device: torch.device
) -> torch.Tensor:
    """Start noise [K, A, dim], drawn in fixed blocks of NOISE_BLOCK agents so that an agent's noise
    depends on its index and the generator only, not on how many agents follow it (padding changes
    nothing for the others)."""
    gen_device = generator.device if generator is not None else device
    blocks = [
        torch.randn((NOISE_BLOCK, num_samples, dim), generator=generator, device=gen_device)
        for _ in range(-(-num_agents // NOISE_BLOCK))
    ]  # [NOISE_BLOCK, K, dim] each
    if not blocks:
        return torch.zeros(num_samples, 0, dim, device=device)
    return torch.cat(blocks)[:num_agents].to(device).permute(1, 0, 2)  # [K, A, dim]


@dataclasses.dataclass(frozen=True)
class Encoded:
    """The scene encoded once.

    Attributes:
        h: [B, A, D] scene feature of every agent.
        nb: neighbour indices and geometry (re-centred frame).
        ref: [B, 2] f64, m, the re-centring reference point in the scene frame.
        speed: [B, A] f32, m/s, current speed (0 for agents missing now).
    """

    h: torch.Tensor  # [B, A, D]
    nb: Neighbours
    ref: torch.Tensor  # [B, 2] f64
    speed: torch.Tensor  # [B, A]


class TSDiT(nn.Module):
    """World-centric traffic scene model; one forward pass serves every agent of the scene."""

    def __init__(self, cfg: ModelConfig, norm: NormStats | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = SceneEncoder(cfg)
        self.future_encoder = FutureEncoder(cfg) if cfg.use_diffusion else None
        self.denoiser = Denoiser(cfg) if cfg.use_diffusion else None
        self.decoder = TrajectoryDecoder(cfg)
        self.schedule = NoiseSchedule.from_config(cfg)
        stats = norm if norm is not None else NormStats()
        self.register_buffer("norm_stats", torch.tensor(stats.to_list(), dtype=torch.float64))
        # MapEncoding per (map_key, lanes, points, device, bf16): used at inference only, dropped
        # whenever the mode or the weights change
        self._map_cache: dict[tuple, MapEncoding] = {}
        # per (map_key, signals, device): the stop lines [S, 2], their validity [S] and a k-d tree over
        # the valid ones (static like the lanes in the bridge; kept only while a scene's are these)
        self._signal_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor, KeyTree]] = {}
        self.to(cfg.device)

    def train(self, mode: bool = True) -> TSDiT:
        self._map_cache.clear()
        self._signal_cache.clear()
        return super().train(mode)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        self._map_cache.clear()
        self._signal_cache.clear()
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    # ---- normalisation statistics ------------------------------------------------------------
    @property
    def norm(self) -> NormStats:
        return NormStats.from_list(self.norm_stats.tolist())

    def set_norm_stats(self, stats: NormStats) -> None:
        """Replace the normalisation statistics (before training; they are saved with the weights)."""
        self.norm_stats.copy_(torch.tensor(stats.to_list(), dtype=torch.float64))

    @property
    def device(self) -> torch.device:
        return self.norm_stats.device

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # ---- encoding ----------------------------------------------------------------------------
    def map_encoding(self, scene: SceneTensors) -> MapEncoding | None:
        """The cached MapEncoding of a keyed scene (a batch of one) at inference; None otherwise."""
        if not (self.cfg.use_map_former and scene.map_key and scene.agent_state.shape[0] == 1
                and not self.training and torch.is_inference_mode_enabled()):  # fmt: skip
            return None
        key = (scene.map_key, *scene.lane_xy.shape[1:3], str(self.device), torch.is_autocast_enabled("cpu"))
        enc = self._map_cache.get(key)
        if enc is None:
            enc = self.encoder.map_former.encode_map(scene.lane_xy[0], scene.lane_valid[0], scene.lane_attr[0])
            while len(self._map_cache) >= MAP_CACHE_SIZE:
                self._map_cache.pop(next(iter(self._map_cache)))
            self._map_cache[key] = enc
        return enc

    def signal_tree(self, scene: SceneTensors) -> KeyTree | None:
        """A k-d tree over a keyed scene's stop lines (scene frame), kept while they stay the same."""
        if self.map_encoding(scene) is None:
            return None
        xy, valid = scene.signal_xy[0], scene.signal_valid[0]  # [S, 2], [S]
        key = (scene.map_key, xy.shape[0], str(self.device))
        kept = self._signal_cache.get(key)
        # the map key promises the lanes only: the stop lines and which of them are valid are checked
        if kept is None or not (torch.equal(kept[0], xy) and torch.equal(kept[1], valid)):
            tree = KeyTree.build(xy.cpu().numpy().astype(np.float64), valid.cpu().numpy())
            kept = (xy.clone(), valid.clone(), tree)
            while len(self._signal_cache) >= MAP_CACHE_SIZE:
                self._signal_cache.pop(next(iter(self._signal_cache)))
            self._signal_cache[key] = kept
        return kept[2]

    def encode(self, scene: SceneTensors) -> Encoded:
        """Re-centre a batched scene, find neighbours once, run the encoder."""
        cfg = self.cfg
        cur_valid = scene.agent_valid[:, :, -1]  # [B, A]
        w = cur_valid.to(torch.float64)[..., None]  # [B, A, 1]
        cur = scene.agent_state[:, :, -1, :2].to(torch.float64)  # [B, A, 2]
        ref = (cur * w).sum(1) / w.sum(1).clamp(min=1)  # [B, 2] f64
        state = scene.agent_state.clone()  # [B, A, T, 4]
        state[..., :2] = (scene.agent_state[..., :2].to(torch.float64) - ref[:, None, None]).float()
        sig_xy = (scene.signal_xy.to(torch.float64) - ref[:, None]).float()  # [B, S, 2]
        map_enc = self.map_encoding(scene)
        lane_xy = None
        if map_enc is not None:  # a known map: its geometry and lane keys/values are encoded already
            cur_np, valid_np = cur[0].cpu().numpy(), cur_valid[0].cpu().numpy()
            k_lanes = min(cfg.k_lanes, map_enc.centroid.shape[0])
            idx, mask = map_enc.tree.query(cur_np, valid_np, k_lanes)  # [A, Kl] x2
            l_idx = torch.from_numpy(idx).to(self.device)  # [A, Kl]
            near_xy = (map_enc.centroid[l_idx] - ref[0]).float()[None]  # [1, A, Kl, 2] re-centred
            lane_knn = (l_idx[None], torch.from_numpy(mask)[None].to(self.device), near_xy, map_enc.direction[l_idx][None])
            k_sig = min(cfg.k_signals, sig_xy.shape[1])
            s_idx, s_mask = self.signal_tree(scene).query(cur_np, valid_np, k_sig)  # [A, Ks] x2
            signal_knn = (torch.from_numpy(s_idx)[None].to(self.device), torch.from_numpy(s_mask)[None].to(self.device))
            centroid = None  # the encoder reads the map's lanes from map_enc
            nb = build_neighbours(cfg, state, scene.agent_valid, scene.predicted, None, None, None, sig_xy,
                                  scene.signal_valid, lane_knn, signal_knn, scene.agent_signal)  # fmt: skip
        elif cfg.use_map_former:
            lane_xy = (scene.lane_xy.to(torch.float64) - ref[:, None, None]).float()  # [B, L, P, 2]
            centroid, direction, piece_valid = lane_geometry(lane_xy, scene.lane_valid)  # [B, L, 2] ...
            nb = build_neighbours(cfg, state, scene.agent_valid, scene.predicted, centroid, direction,
                                  piece_valid, sig_xy, scene.signal_valid, agent_signal=scene.agent_signal)  # fmt: skip
        else:
            centroid = None
            nb = build_neighbours(
                cfg, state, scene.agent_valid, scene.predicted, None, None, None, None, None
            )
        route = None
        if cfg.route_ahead and scene.agent_route is not None:
            route = ((scene.agent_route.to(torch.float64) - ref[:, None, None]).float(), scene.agent_route_valid)
        stats = self.norm
        h = self.encoder(
            state,
            scene.agent_valid,
            scene.agent_size,
            scene.agent_type,
            lane_xy,
            scene.lane_valid,
            scene.lane_attr,
            centroid,
            scene.signal_state,
            nb,
            stats.delta_scale_m,
            stats.speed_scale_mps,
            map_enc,
            route,
        )  # [B, A, D]
        speed = torch.where(cur_valid, scene.agent_state[:, :, -1, 3], torch.zeros_like(cur_valid, dtype=torch.float32))
        return Encoded(h=h, nb=nb, ref=ref, speed=speed)  # speed [B, A]

    # ---- geometry ----------------------------------------------------------------------------
    def _integrate(
        self, deltas_n: torch.Tensor, enc: Encoded, dt: float
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Normalised agent-frame deltas [B, A, T_f, 2] -> xy [B, A, T_f, 2] (re-centred frame), yaw and
        speed [B, A, T_f]."""
        nb = enc.nb
        d = deltas_n * float(self.norm_stats[0])  # [B, A, T_f, 2] m, agent frame
        if self.cfg.residual_cv:
            # the decoder predicts the departure from constant velocity along the current heading
            d = d + torch.stack([enc.speed * dt, torch.zeros_like(enc.speed)], -1)[:, :, None, :]
        c, s = torch.cos(nb.yaw)[..., None], torch.sin(nb.yaw)[..., None]  # [B, A, 1] x2
        dx = c * d[..., 0] - s * d[..., 1]  # [B, A, T_f] scene frame
        dy = s * d[..., 0] + c * d[..., 1]  # [B, A, T_f]
        xy = nb.xy[:, :, None, :] + torch.cumsum(torch.stack([dx, dy], -1), dim=2)  # [B, A, T_f, 2]
        step = torch.sqrt(dx * dx + dy * dy)  # [B, A, T_f]
        heading = torch.atan2(dy, dx)  # [B, A, T_f]
        t_f = step.shape[-1]
        steps = torch.arange(1, t_f + 1, device=step.device).expand_as(step)  # [B, A, T_f]
        last = torch.cummax(
            torch.where(step > STILL_M, steps, torch.zeros_like(steps)), -1
        ).values  # [B, A, T_f]
        cand = torch.cat([nb.yaw[..., None].expand(*heading.shape[:2], 1), heading], -1)  # [B, A, T_f + 1]
        yaw = torch.gather(cand, -1, last)  # [B, A, T_f]
        return xy, yaw, step / dt

    def _future_deltas(
        self, future: FutureTensors, enc: Encoded
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Ground truth in the re-centred frame: xy [B, A, T_f, 2], valid [B, A, T_f], and normalised
        agent-frame deltas [B, A, T_f, 2] with their validity [B, A, T_f]."""
        nb = enc.nb
        gt = (future.state[..., :2].to(torch.float64) - enc.ref[:, None, None]).float()  # [B, A, T_f, 2]
        valid = future.valid & nb.valid[..., None]  # [B, A, T_f]
        prev = torch.cat([nb.xy[:, :, None], gt[:, :, :-1]], 2)  # [B, A, T_f, 2]
        prev_valid = torch.cat([nb.valid[..., None], valid[..., :-1]], -1)  # [B, A, T_f]
        d = gt - prev  # [B, A, T_f, 2]
        c, s = torch.cos(nb.yaw)[..., None], torch.sin(nb.yaw)[..., None]  # [B, A, 1] x2
        scale = float(self.norm_stats[0])
        dn = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1) / scale
        d_valid = valid & prev_valid  # [B, A, T_f]
        return gt, valid, dn * d_valid[..., None], d_valid

    # ---- training ----------------------------------------------------------------------------
    def loss(self, scene: SceneTensors, future: FutureTensors) -> dict[str, torch.Tensor]:
        """Losses of a batched scene: "total", "diffusion", "ade", "fde", "virtual" (weighted in the
        total by the config), plus detached metrics "ade_m" and "fde_m" (plain, in m)."""
        cfg = self.cfg
        if not scene.batched:
            raise ValueError("TSDiT.loss: expected a batched scene (use model.scene.collate)")
        if future.state.shape[-2] != cfg.t_future:
            raise ValueError(f"future has {future.state.shape[-2]} steps, config t_future {cfg.t_future}")
        enc = self.encode(scene)
        gt, valid, dn, d_valid = self._future_deltas(future, enc)
        agents = enc.nb.predicted & valid.any(-1)  # [B, A] agents that count
        step_valid = valid & agents[..., None]  # [B, A, T_f]
        b, a = agents.shape
        wa = losses.start_weights(enc.speed, enc.nb.xy, gt, step_valid, cfg.w_standing, cfg.w_start,
                                  cfg.standing_mps, cfg.start_m)  # [B, A] or None  # fmt: skip
        if cfg.use_diffusion:
            z0 = self.future_encoder(dn, d_valid)  # [B, A, Dz]
            z_dec = z0 + cfg.latent_noise_std * torch.randn_like(z0)  # [B, A, Dz] teacher forcing
            z_dec = z_dec * enc.nb.predicted[..., None]  # [B, A, Dz] other agents' futures stay unknown
            t = torch.randint(0, self.schedule.num_train_steps, (b,), device=z0.device)  # [B]
            noise = torch.randn_like(z0)  # [B, A, Dz]
            z_t = self.schedule.add_noise(z0.detach(), noise, t)  # [B, A, Dz]
            eps = self.denoiser(z_t, t, enc.h, enc.nb)  # [B, A, Dz]
            l_diff = losses.diffusion_mse(eps, noise, agents, wa)
        else:
            z_dec = enc.h.new_zeros(b, a, cfg.latent_dim)  # [B, A, Dz]
            l_diff = enc.h.new_zeros(())
        pred_n = self.decoder(enc.h, z_dec, enc.nb)  # [B, A, T_f, 2]
        xy, _, _ = self._integrate(pred_n, enc, scene.dt)  # [B, A, T_f, 2]
        l_ade = losses.weighted_ade(xy, gt, step_valid, wa)
        l_fde = losses.fde(xy, gt, step_valid, wa)
        l_virt = losses.virtual_huber(xy, gt, step_valid, cfg.huber_delta, wa)
        # the first second decides closed-loop driving (a plan is followed for one to a few steps)
        near = slice(0, min(cfg.near_steps, cfg.t_future))
        l_near = losses.weighted_ade(xy[:, :, near], gt[:, :, near], step_valid[:, :, near], wa)
        total = (cfg.w_diffusion * l_diff + cfg.w_ade * l_ade + cfg.w_fde * l_fde + cfg.w_virtual * l_virt
                 + cfg.w_near * l_near)  # fmt: skip
        l_prior = enc.h.new_zeros(())
        if cfg.use_diffusion and cfg.w_prior > 0:
            # The decoder also learns from the latent the prior itself estimates (the denoiser's clean
            # estimate at the sampled step t), so that at inference, where z comes from the sampler and
            # not from the future, it decodes what the sampler delivers (measured: with teacher forcing
            # alone, sampled-latent ADE at 8 s was 2.5x constant velocity while teacher-forced ADE was low).
            ab = self.schedule.alpha_bar(t).to(z_t)[:, None, None]  # [B, 1, 1]
            z0_hat = (z_t - torch.sqrt(1.0 - ab) * eps) / torch.sqrt(ab)  # [B, A, Dz]
            if cfg.latent_clip > 0:
                z0_hat = z0_hat.clamp(-cfg.latent_clip, cfg.latent_clip)
            z_prior = z0_hat.detach() * enc.nb.predicted[..., None]  # [B, A, Dz]
            xy_p, _, _ = self._integrate(self.decoder(enc.h, z_prior, enc.nb), enc, scene.dt)
            l_prior = (losses.weighted_ade(xy_p, gt, step_valid, wa) + cfg.w_fde * losses.fde(xy_p, gt, step_valid, wa)
                       + cfg.w_near * losses.weighted_ade(xy_p[:, :, near], gt[:, :, near], step_valid[:, :, near], wa))
            total = total + cfg.w_prior * l_prior
        with torch.no_grad():
            m = step_valid.to(xy.dtype)  # [B, A, T_f]
            ade_m = (torch.linalg.norm(xy - gt, dim=-1) * m).sum() / m.sum().clamp(min=1)
        return {"total": total, "diffusion": l_diff, "ade": l_ade, "fde": l_fde, "virtual": l_virt,
                "prior": l_prior, "near": l_near, "ade_m": ade_m, "fde_m": l_fde.detach()}  # fmt: skip

    def forward(self, scene: SceneTensors, future: FutureTensors) -> dict[str, torch.Tensor]:
        return self.loss(scene, future)

    # ---- inference ---------------------------------------------------------------------------
    def sample_latent(self, noise: torch.Tensor, h: torch.Tensor, nb: Neighbours) -> torch.Tensor:
        """DDIM (eta = 0) from noise [K, A, Dz] conditioned on h [K, A, D] -> z [K, A, Dz]."""
        ts = self.schedule.timesteps(self.cfg.sampling_steps)
        x = noise  # [K, A, Dz]
        rel_cache = self.denoiser.rel_embeddings(nb)  # geometry does not change between steps
        for i, t in enumerate(ts):
            t_prev = ts[i + 1] if i + 1 < len(ts) else -1
            tt = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)  # [K]
            eps = self.denoiser(x, tt, h, nb, rel_cache)  # [K, A, Dz]
            x = self.schedule.step(eps.float(), t, t_prev, x.float(), clip=self.cfg.latent_clip).prev_sample
        return x  # [K, A, Dz]

    @torch.inference_mode()
    def generate(
        self, scene: SceneTensors, num_samples: int = 1, generator: torch.Generator | None = None
    ) -> Trajectories:
        """K sampled futures of every agent (the model's one public inference entry).

        `scene` is one unbatched scene (a batch of one is accepted). The encoder runs once; the
        sampling loop and the decoder run on the K samples together. Non-predicted agents and
        non-finite outputs are marked invalid. Different generator seeds give different futures.
        """
        if num_samples < 1:
            raise ValueError(f"num_samples {num_samples}, expected >= 1")
        if scene.batched:
            if scene.agent_state.shape[0] != 1:
                raise ValueError("generate: expected one scene (unbatched, or a batch of one)")
            batch = scene
        else:
            batch = scene.as_batch()
        batch = batch.to(self.device)
        cfg, k = self.cfg, num_samples
        use_bf16 = cfg.bf16_inference and self.device.type == "cpu"
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if use_bf16 else contextlib.nullcontext()
        with ctx:
            enc = self.encode(batch)
            _, a, d = enc.h.shape
            h = enc.h.expand(k, a, d)  # [K, A, D]
            if cfg.use_diffusion:
                noise = agent_noise(a, k, cfg.latent_dim, generator, self.device)  # [K, A, Dz]
                if cfg.start_noise_scale != 1.0:
                    noise = noise * cfg.start_noise_scale
                z = self.sample_latent(noise, h, enc.nb) * enc.nb.predicted[..., None]  # [K, A, Dz]
            else:
                z = h.new_zeros(k, a, cfg.latent_dim)  # [K, A, Dz]
            pred_n = self.decoder(h, z, enc.nb)  # [K, A, T_f, 2]
        xy, yaw, speed = self._integrate(pred_n.float(), enc, batch.dt)  # [K, A, T_f, 2], [K, A, T_f] x2
        xy = (xy.to(torch.float64) + enc.ref[:, None, None]).float()  # [K, A, T_f, 2] scene frame
        finite = torch.isfinite(xy).all(-1) & torch.isfinite(yaw) & torch.isfinite(speed)  # [K, A, T_f]
        valid = finite & enc.nb.predicted[:, :, None]  # [K, A, T_f]
        return Trajectories(xy=xy, yaw=yaw, speed=speed, valid=valid, dt=batch.dt)


def generate(
    model: TSDiT, scene: SceneTensors, num_samples: int = 1, generator: torch.Generator | None = None
) -> Trajectories:
    """Thin wrapper of `TSDiT.generate()`."""
    return model.generate(scene, num_samples=num_samples, generator=generator)
