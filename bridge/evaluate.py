"""`tsdit-sumo evaluate`: open-loop scores on recorded shards, or closed-loop runs in SUMO.

Open loop (`--data DIR`): every window of the shards (up to `--max-windows`) is predicted by the
model (K samples, when a checkpoint is available) and by two baselines on the same windows:

- `cv`: constant velocity: the current speed along the current heading.
- `ca`: constant acceleration: the speed change over the last 2-5 valid history steps, along the
  current heading, speed clamped at >= 0.

Only agents marked `predicted` are scored. ADE/FDE/minADE/minFDE (m) come from
`model.metrics.displacement_errors` per window and are pooled over windows weighted by the agents
each averages over (which equals the mean over all agents). Speed and heading MMD use one
bandwidth per feature for every policy, the median heuristic on the logged values, so the policies
are comparable; the bandwidths are stated in `metrics.json`. Per policy also: ADE and minADE at 8 s
split by what each agent's logged future does (`by_manoeuvre`: turning, straight, standing; see
`model.metrics.manoeuvre_classes`), and how often agents standing now have moved off after 1 s in
the log and in the samples (`move_off_1s`, `model.metrics.move_off`). Plots: ADE(t) per policy, a
few agents' trajectories over the lanes, speed histograms.

Closed loop (`--scenario X.sumocfg`): K rollouts (seeds 0..K-1) of `--policy` and one native
`sumo` run (seed 0) as the reference, each `Loop(RunConfig(...)).run()` in its own spawned process
(libsumo allows one simulation per process), with the closed-loop monitor on. Reports each run's
summary counts and monitor counts, and the WOSAC-style realism of the native run's features under
the rollouts' (`model.metrics.realism_scores`).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import json
import logging
import multiprocessing
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bridge.errors import InputError
from model import metrics as M

log = logging.getLogger(__name__)

HORIZONS_S = (1, 3, 5, 8)
MAX_PER_WINDOW = 4000  # MMD samples kept per window and side (fixed seed); mmd() subsamples further
BASELINES = ("cv", "ca")
MOVE_OFF_S = 1.0  # horizon of the move-off check of agents standing now (`M.move_off`)


# ================================================================================================
# Baselines
# ================================================================================================


def _rollout_speed(xy0: np.ndarray, yaw0: np.ndarray, speed: np.ndarray, dt: float) -> np.ndarray:
    """Positions along a fixed heading: xy0 [A, 2], yaw0 [A], speed [A, T] m/s -> [A, T, 2]."""
    dist = np.cumsum(speed, axis=1) * dt  # [A, T] m
    heading = np.stack([np.cos(yaw0), np.sin(yaw0)], -1)  # [A, 2]
    return xy0[:, None, :] + dist[..., None] * heading[:, None, :]


def constant_velocity(state: np.ndarray, t_future: int, dt: float) -> dict[str, np.ndarray]:
    """state [A, T_h, 4] (x, y, yaw, speed), last = now -> {"xy" [A, T_f, 2], "yaw", "speed" [A, T_f]}."""
    now = state[:, -1].astype(np.float64)  # [A, 4]
    speed = np.repeat(now[:, 3:4], t_future, axis=1)  # [A, T_f]
    return {
        "xy": _rollout_speed(now[:, :2], now[:, 2], speed, dt),
        "yaw": np.repeat(now[:, 2:3], t_future, axis=1),
        "speed": speed,
    }


def constant_acceleration(
    state: np.ndarray, valid: np.ndarray, t_future: int, dt: float, max_steps: int = 5
) -> dict[str, np.ndarray]:
    """Constant acceleration along the current heading, speed clamped at >= 0.

    The acceleration is (v_now - v_{now-n+1}) / ((n - 1) dt) over the last n consecutive valid
    history steps, n = min(5, that run's length); agents with fewer than 2 keep their speed.
    state [A, T_h, 4], valid [A, T_h] -> {"xy" [A, T_f, 2], "yaw", "speed" [A, T_f]}.
    """
    a, t_h = valid.shape
    now = state[:, -1].astype(np.float64)
    m = min(max_steps, t_h)
    tail = valid[:, t_h - m :][:, ::-1]  # [A, m] newest first
    run = np.where(tail.all(1), m, np.argmin(tail, axis=1))  # [A] consecutive valid steps from now
    n = np.clip(run, 0, m)
    ok = n >= 2
    back = state[np.arange(a), t_h - np.maximum(n, 1), 3].astype(np.float64)  # [A] speed n-1 steps ago
    acc = np.where(ok, (now[:, 3] - back) / (np.maximum(n - 1, 1) * dt), 0.0)  # [A] m/s^2
    k = np.arange(1, t_future + 1, dtype=np.float64) * dt  # [T_f] s
    speed = np.maximum(now[:, 3:4] + acc[:, None] * k[None, :], 0.0)  # [A, T_f]
    return {
        "xy": _rollout_speed(now[:, :2], now[:, 2], speed, dt),
        "yaw": np.repeat(now[:, 2:3], t_future, axis=1),
        "speed": speed,
    }


# ================================================================================================
# Open loop
# ================================================================================================


@dataclasses.dataclass
class _Acc:
    """Pooled open-loop statistics of one policy."""

    k: int = 1
    windows: int = 0
    agents: int = 0
    sums: dict = dataclasses.field(default_factory=dict)  # metric -> [sum of value * count, count]
    err_t: np.ndarray | None = None  # [T] sum of sample-0 errors per step
    min_err_t: np.ndarray | None = None  # [T] sum of per-agent min-over-K errors per step
    n_t: np.ndarray | None = None  # [T] valid (agent, step) counts
    speed: list = dataclasses.field(default_factory=list)
    yaw: list = dataclasses.field(default_factory=list)
    by_class: dict = dataclasses.field(default_factory=dict)  # manoeuvre -> metric -> [sum, count]
    moved_off: dict = dataclasses.field(default_factory=dict)  # M.move_off metric -> [sum, count]

    def add(self, pred_xy, pred_yaw, pred_speed, gt, gt_valid, mask, dt, rng, classes, now) -> None:
        """pred_* [K, A, T(, 2)], gt [A, T, 4], gt_valid [A, T], mask [A], classes [A] (index into
        `M.MANOEUVRES`, -1: not scored by manoeuvre), now [A, 4] (x, y, yaw, speed)."""
        res = M.displacement_errors(pred_xy, gt[..., :2], gt_valid, mask, dt=dt, horizons_s=HORIZONS_S)
        self._pool(self.sums, res)
        self._pool(self.moved_off, M.move_off(now[:, :2], now[:, 3], pred_xy, gt[..., :2], gt_valid, mask, dt=dt,
                                          horizon_s=MOVE_OFF_S))  # fmt: skip
        last = HORIZONS_S[-1]
        if pred_xy.shape[2] == round(last / dt):  # the split is by what the agent does at that horizon
            for c, name in enumerate(M.MANOEUVRES):
                part = M.displacement_errors(pred_xy, gt[..., :2], gt_valid, mask & (classes == c), dt=dt,
                                             horizons_s=(last,))  # fmt: skip
                self._pool(self.by_class.setdefault(name, {}), part)
        v = gt_valid & mask[:, None]  # [A, T]
        err = np.linalg.norm(pred_xy - gt[None, ..., :2], axis=-1)  # [K, A, T]
        err = np.where(v[None] & np.isfinite(err), err, 0.0)
        t = err.shape[-1]
        if self.err_t is None:
            self.err_t, self.min_err_t, self.n_t = np.zeros(t), np.zeros(t), np.zeros(t)
        t = min(t, len(self.err_t))
        self.err_t[:t] += err[0, :, :t].sum(0)
        self.min_err_t[:t] += err[:, :, :t].min(0).sum(0)
        self.n_t[:t] += v[:, :t].sum(0)
        self.windows += 1
        self.agents += int(mask.sum())
        kk = pred_speed.shape[0]
        self.k = kk
        vk = np.broadcast_to(v[None], (kk, *v.shape))
        for store, values in ((self.speed, pred_speed[vk]), (self.yaw, pred_yaw[vk])):
            if len(values) > MAX_PER_WINDOW:
                values = values[np.sort(rng.choice(len(values), MAX_PER_WINDOW, replace=False))]
            store.append(values.astype(np.float32))

    @staticmethod
    def _pool(sums: dict, res: dict) -> None:
        for name, r in res.items():
            if r.valid:
                s = sums.setdefault(name, [0.0, 0])
                s[0] += r.value * r.count
                s[1] += r.count

    def table(self, gt_speed, gt_yaw, bw_speed: float, bw_heading: float) -> dict[str, Any]:
        out: dict[str, Any] = {"windows": self.windows, "agents": self.agents, "k": self.k}
        mean = lambda s: round(s[0] / s[1], 6) if s and s[1] else None  # noqa: E731
        for name in ("ade", "fde", "min_ade", "min_fde"):
            for h in HORIZONS_S:
                out[f"{name}_{h}s"] = mean(self.sums.get(f"{name}_{h}s"))
        # ADE at the last horizon by what the logged future does (turning, straight, standing): its
        # agents, their share of the agents and of the summed error, ADE and minADE
        h = HORIZONS_S[-1]
        ade = {n: self.by_class.get(n, {}).get(f"ade_{h}s", [0.0, 0]) for n in M.MANOEUVRES}
        n_all, err_all = sum(s[1] for s in ade.values()), sum(s[0] for s in ade.values())
        out["by_manoeuvre"] = {
            n: {"agents": s[1], "share": round(s[1] / n_all, 4) if n_all else None,
                f"ade_{h}s": mean(s), f"min_ade_{h}s": mean(self.by_class.get(n, {}).get(f"min_ade_{h}s")),
                "error_share": round(s[0] / err_all, 4) if err_all else None}
            for n, s in ade.items()
        }  # fmt: skip
        # agents standing now: how many have moved off after MOVE_OFF_S in the log and in the samples
        out[f"move_off_{MOVE_OFF_S:g}s"] = {"standing_agents": (self.moved_off.get("logged_share") or [0, 0])[1],
                                            **{k: mean(v) for k, v in self.moved_off.items()}}  # fmt: skip
        sp = np.concatenate(self.speed) if self.speed else np.zeros(0)
        yw = np.concatenate(self.yaw) if self.yaw else np.zeros(0)
        r_s = M.mmd(sp, gt_speed, bandwidth=bw_speed)
        emb = lambda y: np.stack([np.cos(y), np.sin(y)], 1)  # noqa: E731
        r_h = M.mmd(emb(yw), emb(gt_yaw), bandwidth=bw_heading)
        out["speed_mmd"] = round(r_s.value, 8) if r_s.valid else None
        out["heading_mmd"] = round(r_h.value, 8) if r_h.valid else None
        return out

    def ade_curve(self) -> tuple[np.ndarray, np.ndarray]:
        n = np.maximum(self.n_t, 1)
        return self.err_t / n, self.min_err_t / n


def _median_bandwidth(x: np.ndarray, seed: int = 0) -> float:
    """Median pairwise distance of at most 1,000 rows of x [N, d] (1.0 when degenerate)."""
    if len(x) < 2:
        return 1.0
    if len(x) > 1000:
        x = x[np.sort(np.random.default_rng(seed).choice(len(x), 1000, replace=False))]
    d = np.sqrt(np.maximum(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1), 0.0))[np.triu_indices(len(x), 1)]
    med = float(np.median(d)) if d.size else 1.0
    return med if med > 0 else 1.0


def _load_model(checkpoint: str | None, sampling_steps: int | None = None, noise_scale: float | None = None):
    """(model or None, path or None, reason when None); `sampling_steps` and `noise_scale` replace the
    checkpoint's."""
    from bridge.policies import default_checkpoint

    path = Path(checkpoint) if checkpoint else default_checkpoint()
    if not path.is_file():
        if checkpoint:
            raise InputError(str(path), "no such checkpoint file")
        return None, None, f"no checkpoint ({path} does not exist): baselines only"
    try:
        from bridge.policies import load_model
    except ImportError as e:
        raise InputError(str(path), f"cannot load checkpoints ({e})") from None
    model, _extra = load_model(path, "cpu", sampling_steps, noise_scale)
    return model, str(path), None


def _windows(data: Path, max_windows: int | None):
    """Yield (shard name, window index, scene, future) over the shard folder's manifest."""
    from model.data.shards import ShardError, read_manifest, read_shard

    try:
        manifest = read_manifest(data)
    except ShardError as e:
        raise InputError(str(data), str(e).split(": ", 1)[-1]) from None
    n = 0
    for entry in manifest["shards"]:
        try:
            shard = read_shard(data / entry["file"], entry)
        except (ShardError, KeyError) as e:
            raise InputError(str(data / str(entry.get("file", "?"))), str(e).split(": ", 1)[-1]) from None
        for w in range(shard.num_windows):
            if max_windows is not None and n >= max_windows:
                return
            scene, future = shard.window(w)
            n += 1
            yield entry["file"], w, scene, future


def evaluate_open_loop(
    data: str | Path,
    out: str | Path,
    checkpoint: str | None = None,
    k: int = 6,
    max_windows: int | None = None,
    seed: int = 0,
    plots: bool = True,
    sampling_steps: int | None = None,
    noise_scale: float | None = None,
) -> dict:
    """Score the model (if any) and the baselines on the shards in `data`; write metrics.json and
    plots into `out`. `sampling_steps` and `noise_scale` replace the checkpoint's DDIM steps and
    start-noise scale. Returns the metrics dict."""
    data, out = Path(data), Path(out)
    if not data.is_dir():
        raise InputError(str(data), "no such folder")
    if k < 1:
        raise InputError("--k", f"must be at least 1, got {k}")
    model, ckpt, why = _load_model(checkpoint, sampling_steps, noise_scale)
    if model is None:
        log.info("%s", why)
    names = (["model"] if model is not None else []) + list(BASELINES)
    acc = {n: _Acc() for n in names}
    rng = np.random.default_rng(seed)
    gt_speed, gt_yaw = [], []
    examples = []  # a few windows kept for the trajectory plot
    for n_win, (_file, _w, scene, future) in enumerate(_windows(data, max_windows)):
        gt = future.state.double().numpy()  # [A, T_f, 4]
        gv = future.valid.numpy()  # [A, T_f]
        mask = scene.predicted.numpy() & scene.agent_valid[:, -1].numpy()  # [A]
        if not mask.any():
            continue
        t_f, dt = gt.shape[1], float(scene.dt)
        state = scene.agent_state.double().numpy()
        classes = M.manoeuvre_classes(state[:, -1, :2], state[:, -1, 2], gt[..., :2], gt[..., 2], gv)  # [A]
        preds = {
            "cv": constant_velocity(state, t_f, dt),
            "ca": constant_acceleration(state, scene.agent_valid.numpy(), t_f, dt),
        }
        preds = {n: {q: v[None] for q, v in p.items()} for n, p in preds.items()}  # add K = 1
        if model is not None:
            gen = torch.Generator().manual_seed(seed * 1_000_003 + n_win)
            traj = model.generate(scene, num_samples=k, generator=gen)
            tt = min(traj.xy.shape[2], t_f)  # a shorter model horizon: longer ones are null
            preds["model"] = {
                "xy": traj.xy[:, :, :tt].double().numpy(),
                "yaw": traj.yaw[:, :, :tt].double().numpy(),
                "speed": traj.speed[:, :, :tt].double().numpy(),
            }
        for n in names:
            p = preds[n]
            tn = p["xy"].shape[2]
            acc[n].add(p["xy"], p["yaw"], p["speed"], gt[:, :tn], gv[:, :tn], mask, dt, rng, classes, state[:, -1])
        v = gv & mask[:, None]
        for store, values in ((gt_speed, gt[..., 3][v]), (gt_yaw, gt[..., 2][v])):
            if len(values) > MAX_PER_WINDOW:
                values = values[np.sort(rng.choice(len(values), MAX_PER_WINDOW, replace=False))]
            store.append(values)
        if len(examples) < 1:
            examples.append((scene, gt, gv, mask, preds))
    if not acc["cv"].windows:
        raise InputError(str(data), "no window with a predicted agent")
    gs = np.concatenate(gt_speed)
    gy = np.concatenate(gt_yaw)
    emb = np.stack([np.cos(gy), np.sin(gy)], 1)
    bw_s, bw_h = _median_bandwidth(gs[:, None]), _median_bandwidth(emb)
    table = {n: acc[n].table(gs, gy, bw_s, bw_h) for n in names}
    open_loop = {"model" if n == "model" else n: table[n] for n in names}
    if model is None:
        open_loop["model"] = None
    metrics = {
        "data": str(data),
        "checkpoint": ckpt,
        "model": ckpt,
        "sampling_steps": None if model is None else int(model.cfg.sampling_steps),
        "start_noise_scale": None if model is None else float(model.cfg.start_noise_scale),
        "note": why,
        "horizons_s": list(HORIZONS_S),
        "mmd": {
            "kernel": "gaussian",
            "estimator": "biased",
            "speed_bandwidth_mps": round(bw_s, 6),
            "heading_bandwidth": round(bw_h, 6),
            "heading_embedding": "(cos yaw, sin yaw), bandwidth in chord length",
            "bandwidth_rule": "median pairwise distance of the logged values (<= 1,000 points), shared by all policies",
        },
        "metrics": {"open_loop": open_loop},
    }
    out.mkdir(parents=True, exist_ok=True)
    if plots:
        curves = {n: acc[n].ade_curve() for n in names}
        dt = float(examples[0][0].dt) if examples else 0.1
        metrics["plots"] = _plot_open_loop(out, curves, dt, examples, gs, acc)
    _write_json(out / "metrics.json", metrics)
    return metrics


def _write_json(path: Path, data: dict) -> None:
    from bridge.loop import write_json_atomic

    write_json_atomic(path, data)


def _plot_open_loop(out: Path, curves, dt, examples, gt_speed, acc) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    colors = {"model": "tab:blue", "cv": "tab:red", "ca": "tab:orange"}
    fig, ax = plt.subplots(figsize=(6, 4))
    for n, (ade, min_ade) in curves.items():
        t = (np.arange(len(ade)) + 1) * dt
        ax.plot(t, ade, label=f"{n} (sample 0)", color=colors.get(n))
        if n == "model":
            ax.plot(t, min_ade, "--", label="model (min over K)", color=colors.get(n))
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("mean displacement error (m)")
    ax.set_title("error against horizon")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "ade_vs_horizon.png", dpi=100)
    plt.close(fig)
    files.append("ade_vs_horizon.png")

    if examples:
        scene, gt, gv, mask, preds = examples[0]
        fig, ax = plt.subplots(figsize=(6, 6))
        lane_xy, lane_valid = scene.lane_xy.numpy(), scene.lane_valid.numpy()
        for pl, ok in zip(lane_xy, lane_valid):
            ax.plot(pl[ok, 0], pl[ok, 1], color="0.8", lw=0.8, zorder=1)
        agents = np.flatnonzero(mask)[:4]
        hist = scene.agent_state.numpy()
        for i in agents:
            hv = scene.agent_valid[i].numpy()
            ax.plot(hist[i, hv, 0], hist[i, hv, 1], color="0.3", lw=1.5)
            ax.plot(
                gt[i, gv[i], 0],
                gt[i, gv[i], 1],
                color="k",
                lw=2,
                label="ground truth" if i == agents[0] else None,
            )
            if "model" in preds:
                for s in range(preds["model"]["xy"].shape[0]):
                    ax.plot(*preds["model"]["xy"][s, i].T, color="tab:blue", lw=0.8, alpha=0.6,
                            label="model samples" if i == agents[0] and s == 0 else None)  # fmt: skip
            ax.plot(*preds["cv"]["xy"][0, i].T, "--", color="tab:red", lw=1.2,
                    label="cv" if i == agents[0] else None)  # fmt: skip
        if len(agents):
            sel = np.concatenate([gt[agents][gv[agents]][:, :2], hist[agents, -1, :2]])
            lo, hi = sel.min(0) - 20, sel.max(0) + 20
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_title("trajectories (scene frame, m)")
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "trajectories.png", dpi=100)
        plt.close(fig)
        files.append("trajectories.png")

    fig, ax = plt.subplots(figsize=(6, 4))
    bins = np.linspace(0.0, max(float(gt_speed.max()) if len(gt_speed) else 1.0, 1.0) * 1.2, 40)
    ax.hist(gt_speed, bins=bins, density=True, histtype="stepfilled", color="0.8", label="ground truth")
    for n, a in acc.items():
        sp = np.concatenate(a.speed) if a.speed else np.zeros(0)
        ax.hist(sp, bins=bins, density=True, histtype="step", lw=1.5, color=colors.get(n), label=n)
    ax.set_xlabel("speed (m/s)")
    ax.set_ylabel("density")
    ax.set_title("speed: predicted vs ground truth")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "speed_hist.png", dpi=100)
    plt.close(fig)
    files.append("speed_hist.png")
    return files


# ================================================================================================
# Closed loop
# ================================================================================================


def _run_one(cfg) -> dict:
    """Worker (own process): one monitored run -> {"summary", "monitor", "out"}."""
    from bridge.monitor import run_with_monitor

    summary = run_with_monitor(cfg)
    mon_path = Path(cfg.out) / "monitor.json"
    monitor = json.loads(mon_path.read_text()) if mon_path.is_file() else None
    return {"summary": summary, "monitor": monitor, "out": str(cfg.out)}


def _feature_arrays(runs: list[Path], ref: Path) -> dict[str, Any] | None:
    """Align the reference run's sampled features (log) with the rollouts' (sim) by vehicle id and
    sampled step -> realism_scores inputs, or None when features are missing."""
    from bridge.monitor import FEATURES, load_features

    if not (ref / "features.npz").is_file() or not all((r / "features.npz").is_file() for r in runs):
        return None
    log_f = load_features(ref / "features.npz")
    ids = log_f["vehicle_ids"]
    steps = np.unique(log_f["sample_step"])
    a, t = len(ids), len(steps)
    col = {int(s): i for i, s in enumerate(steps)}
    valid = np.zeros((a, t), bool)
    li = log_f["sample_vehicle"].astype(np.int64)
    lt = np.fromiter((col[int(s)] for s in log_f["sample_step"]), np.int64, len(li))
    valid[li, lt] = True
    logs = {}
    for f in FEATURES:
        x = np.full((a, t), np.nan, np.float32)
        x[li, lt] = log_f[f]
        logs[f] = x
    row = {str(v): i for i, v in enumerate(ids)}
    sims = {f: np.full((len(runs), a, t), np.nan, np.float32) for f in FEATURES}
    sim_coll = np.zeros((len(runs), a), bool)
    sim_off = np.zeros((len(runs), a), bool)
    seen = np.zeros(a, bool)
    for k, r in enumerate(runs):
        z = load_features(r / "features.npz")
        rid = np.array([row.get(str(v), -1) for v in z["vehicle_ids"]], np.int64)  # run row -> log row
        have = rid >= 0
        seen[rid[have]] = True
        sim_coll[k, rid[have]] = z["vehicle_collided"][have]
        sim_off[k, rid[have]] = z["vehicle_offroad"][have]
        si = rid[z["sample_vehicle"].astype(np.int64)]
        st = np.fromiter((col.get(int(s), -1) for s in z["sample_step"]), np.int64, len(si))
        ok = (si >= 0) & (st >= 0)
        for f in FEATURES:
            sims[f][k, si[ok], st[ok]] = z[f][ok]
    valid &= seen[:, None]  # score vehicles that exist in at least one rollout
    return {
        "sim_features": sims,
        "log_features": logs,
        "sim_collision": sim_coll,
        "log_collision": log_f["vehicle_collided"].astype(bool),
        "sim_offroad": sim_off,
        "log_offroad": log_f["vehicle_offroad"].astype(bool),
        "valid": valid,
    }


def _mr(r: M.MetricResult) -> dict:
    return {"value": round(r.value, 8) if r.valid else None, "valid": r.valid, "count": r.count}


def _counts(res: dict) -> dict:
    s, m = res["summary"], res["monitor"]
    out = {
        "steps": s["steps"],
        "vehicles": s["vehicles"]["seen"],
        "vehicle_km": s["vehicle_km"],
        "sumo_collisions": s["events"]["collisions"],
        "teleports": s["events"]["teleports"],
        "emergency_brakes": s["events"]["emergency_brakes"],
        "handbacks": s["events"]["handbacks"],
        "mean_speed_mps": s["traffic"]["mean_speed_mps"],
        "mean_travel_time_s": s["traffic"]["mean_travel_time_s"],
        "throughput_veh_per_h": s["traffic"]["throughput_veh_per_h"],
    }
    if m is not None:
        for g in ("all", "learned"):
            b = m[g]
            out[g] = {k: b[k] for k in ("collisions", "offroad_events", "offroad_vehicles",
                                       "red_light_violations", "vehicle_km", "per_1000_vkm")}  # fmt: skip
    return out


def evaluate_closed_loop(
    scenario: str,
    policy: str,
    rollouts: int,
    steps: int,
    out: str | Path,
    learned: str = "all",
    checkpoint: str | None = None,
    jobs: int = 2,
    sampling_steps: int | None = None,
    noise_scale: float | None = None,
) -> dict:
    """K rollouts of `policy` and the native reference, each in its own process; writes metrics.json."""
    from bridge.config import RunConfig
    from bridge.scenario import load_scenario

    load_scenario(scenario)  # bad input fails here, in one line
    if rollouts < 1:
        raise InputError("--rollouts", f"must be at least 1, got {rollouts}")
    out = Path(out)
    base = RunConfig(scenario=str(Path(scenario).resolve()), policy=policy, checkpoint=checkpoint,
                     learned=learned, steps=steps, fcd=False, progress=False, sampling_steps=sampling_steps,
                     noise_scale=noise_scale,
                     threads=max(1, (os.cpu_count() or 1) // max(1, jobs))).validate("evaluate")  # fmt: skip
    cfgs = {f"{policy}-s{k}": dataclasses.replace(base, seed=k, out=str(out / "rollouts" / f"{policy}-s{k}"))
            for k in range(rollouts)}  # fmt: skip
    ref_cfg = dataclasses.replace(base, policy="sumo", seed=0, out=str(out / "reference" / "sumo-s0"))
    ctx = multiprocessing.get_context("spawn")
    results: dict[str, dict] = {}
    with cf.ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=ctx) as pool:
        futs = {pool.submit(_run_one, c): n for n, c in {**cfgs, "reference": ref_cfg}.items()}
        for fut in cf.as_completed(futs):
            name = futs[fut]
            try:
                results[name] = fut.result()
            except InputError:
                raise
            except Exception as e:  # noqa: BLE001 - a run that crashed is reported, not fatal
                raise RuntimeError(f"closed-loop run {name} failed: {type(e).__name__}: {e}") from e
    feats = _feature_arrays([Path(cfgs[n].out) for n in cfgs], Path(ref_cfg.out))
    realism = None
    if feats is not None:
        realism = {n: _mr(r) for n, r in M.realism_scores(**feats).items()}
    metrics = {
        "scenario": str(scenario),
        "policy": policy,
        "learned": learned,
        "steps": steps,
        "metrics": {
            "closed_loop": {
                "reference": _counts(results["reference"]),
                "rollouts": {n: _counts(results[n]) for n in cfgs},
                "realism": realism,
                "realism_note": "likelihood of the native sumo run's sampled features (log) under the "
                "rollouts' per-vehicle histograms (sim), model.metrics.realism_scores",
            }
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "metrics.json", metrics)
    return metrics


# ================================================================================================
# CLI
# ================================================================================================


def register(subparsers) -> argparse.ArgumentParser:
    """Add `evaluate` to the CLI's subparsers; sets func=handler."""
    p = subparsers.add_parser("evaluate", help="open-loop (--data) or closed-loop (--scenario) evaluation")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--data", help="shard folder (from `tsdit-sumo record` or an importer): open loop")
    g.add_argument("--scenario", help=".sumocfg: closed loop in SUMO")
    p.add_argument("--checkpoint", help="model checkpoint (default: the bundled one)")
    p.add_argument("--k", type=int, default=6, help="samples per window (open loop)")
    p.add_argument("--max-windows", type=int, dest="max_windows", help="score at most N windows")
    p.add_argument("--seed", type=int, default=0, help="sampling seed (open loop)")
    p.add_argument("--sampling-steps", type=int, dest="sampling_steps",
                   help="DDIM steps of the model's sampler (default: the checkpoint's)")
    p.add_argument("--noise-scale", type=float, dest="noise_scale",
                   help="the model sampler's start noise times this, 0..1 (default: the checkpoint's)")
    p.add_argument("--no-plots", dest="plots", action="store_false", help="skip the PNG plots")
    p.add_argument("--policy", default="tsdit", choices=("sumo", "cv", "tsdit"), help="closed loop: policy")
    p.add_argument("--rollouts", type=int, default=4, help="closed loop: rollouts (seeds 0..K-1)")
    p.add_argument("--steps", type=int, default=600, help="closed loop: steps per run")
    p.add_argument("--learned", default="all", help="closed loop: learned-vehicle selector")
    p.add_argument("-j", "--jobs", type=int, default=2, help="closed loop: parallel processes")
    p.add_argument("--out", default="runs/evaluate", help="output folder")
    p.set_defaults(func=handler)
    return p


def handler(args) -> int:
    if args.data:
        m = evaluate_open_loop(
            args.data, args.out, args.checkpoint, args.k, args.max_windows, args.seed, args.plots, args.sampling_steps,
            args.noise_scale,
        )
        for n, row in m["metrics"]["open_loop"].items():
            if row is None:
                log.info("%s: none (%s)", n, m["note"])
            else:
                start = row[f"move_off_{MOVE_OFF_S:g}s"]
                log.info("%s: windows %d agents %d ade_8s %s fde_8s %s min_ade_8s %s; of %d standing, moved off "
                         "after %gs: %s sampled, %s logged", n, row["windows"], row["agents"], row["ade_8s"],
                         row["fde_8s"], row["min_ade_8s"], start["standing_agents"], MOVE_OFF_S,
                         start.get("sampled_share"), start.get("logged_share"))  # fmt: skip
    else:
        m = evaluate_closed_loop(args.scenario, args.policy, args.rollouts, args.steps, args.out,
                                 args.learned, args.checkpoint, args.jobs, args.sampling_steps,
                                 args.noise_scale)  # fmt: skip
        meta = (m["metrics"]["closed_loop"]["realism"] or {}).get("meta")
        log.info("closed loop %s x%d: realism meta %s", args.policy, args.rollouts, meta)
    log.info("wrote %s", Path(args.out) / "metrics.json")
    return 0
