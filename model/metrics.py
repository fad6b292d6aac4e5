"""One metrics library for open-loop evaluation, closed-loop run summaries and regression reports.

Everything is numpy on the axis vocabulary of `model.scene`: `K` samples (or rollouts), `A` agents,
`T` steps, `L` lanes, `P` points per polyline, `S` signal stop lines, `N` generic rows. Positions are
box centres in metres (scene or network frame, the caller's choice, as long as it is one frame),
yaw is radians counter-clockwise from +x, speeds m/s, time s. Torch tensors are accepted anywhere
an array is (converted with `np.asarray` after `.detach().cpu()`).

Every scalar metric returns a `MetricResult(value, valid, count, params)`: `valid=False` (and
`value=nan`) when nothing qualified, so an empty input never silently reads as a perfect score.
Per-step closed-loop helpers (`box_overlaps`, `DrivableArea.offroad`, `time_to_collision`, ...)
return arrays, vectorised over vehicles with KD-tree candidate search so the bridge can call them
every step on 2,000 vehicles; the caller turns counts into rates with `rate_per_1000_vkm`.

Realism follows the definitions of the Waymo Open Sim Agents Challenge (WOSAC): per agent, a
histogram of the simulated feature pooled over the K rollouts and T steps ("independent
timesteps"), Laplace-smoothed; the log-likelihood of each valid logged (agent, step) value under it;
the score is exp(mean log-likelihood) over all valid (agent, step); collision and off-road are
per-agent Bernoulli terms; the meta score is a weighted mean (see `RealismConfig`). This module is
an independent re-implementation from the published definitions; no WOSAC code is used.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.path import Path
from scipy.spatial import cKDTree

__all__ = [
    "MetricResult",
    "displacement_errors",
    "mmd",
    "speed_mmd",
    "heading_mmd",
    "position_mmd",
    "box_corners",
    "box_offsets",
    "box_overlaps",
    "pair_axes",
    "pair_extents",
    "pair_turns",
    "centres_overlap",
    "centres_separation",
    "collided_agents",
    "DrivableArea",
    "distance_to_road_edge",
    "red_light_crossings",
    "rate_per_1000_vkm",
    "time_to_collision",
    "distance_to_nearest_object",
    "kinematic_features",
    "HistogramSpec",
    "RealismConfig",
    "realism_scores",
]

RED = 1  # SignalState.RED (model.scene); kept as a literal so this module imports nothing heavy


@dataclasses.dataclass(frozen=True)
class MetricResult:
    """One metric value and whether it means anything.

    Attributes:
        value: the metric (float; nan when not valid). Units are given by the function returning it.
        valid: False when no sample qualified (no valid agent, empty input, zero distance driven).
        count: how many samples the value is over (agents, points, (agent, step) pairs, ...).
        params: how it was computed where that matters (kernel, bandwidth, bins, weights, ...).
    """

    value: float
    valid: bool
    count: int = 0
    params: dict[str, Any] = dataclasses.field(default_factory=dict)

    @staticmethod
    def invalid(params: dict[str, Any] | None = None) -> MetricResult:
        return MetricResult(float("nan"), False, 0, dict(params or {}))


def _np(x, dtype=None) -> np.ndarray:
    """numpy view of an array-like or torch tensor (detached, on CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu()
    return np.asarray(x, dtype=dtype)


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance (m) from points p to segments a-b; all [..., 2], broadcast -> [...]."""
    ab = b - a
    ap = p - a
    den = np.einsum("...d,...d->...", ab, ab)
    t = np.einsum("...d,...d->...", ap, ab) / np.where(den > 0, den, 1.0)
    t = np.clip(t, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1)


# ================================================================================================
# Open loop
# ================================================================================================


def displacement_errors(
    pred_xy,  # [K, A, T, 2] m, steps 1..T after now
    gt_xy,  # [A, T, 2] m
    gt_valid,  # [A, T] bool
    agent_mask,  # [A] bool, agents to score (e.g. `predicted`)
    dt: float = 0.1,
    horizons_s: Sequence[float] = (1, 3, 5, 8),
) -> dict[str, MetricResult]:
    """ADE / FDE of sample 0 and minADE / minFDE over the K samples, at each horizon (m).

    Step index `t` (0-based) of the future is at time `(t + 1) * dt`; horizon `h` s covers the first
    `n = round(h / dt)` steps. `ade_{h}s`: per agent the mean error over its valid steps among those
    `n`, then the mean over agents with at least one such step. `fde_{h}s`: the error at step `n`
    (index n-1); agents whose step n is invalid are excluded. `min_ade_{h}s` / `min_fde_{h}s`: the
    same per agent and sample, minimum over samples per agent, then mean over agents. A horizon
    longer than T, or one where no agent qualifies, gives `valid=False`. `count` = agents averaged.

    Returns:
        dict with keys ade_{h}s, fde_{h}s, min_ade_{h}s, min_fde_{h}s for every h (h printed as an
        integer when it is one, e.g. "ade_3s", else like "ade_2.5s").
    """
    pred = _np(pred_xy, np.float64)
    gt = _np(gt_xy, np.float64)
    valid = _np(gt_valid, bool)
    mask = _np(agent_mask, bool)
    if pred.ndim == 3:  # a single sample without the K axis
        pred = pred[None]
    k, a, t, _ = pred.shape
    if gt.shape != (a, t, 2) or valid.shape != (a, t) or mask.shape != (a,):
        raise ValueError(
            f"displacement_errors: shapes pred {pred.shape}, gt {gt.shape}, valid {valid.shape}, "
            f"mask {mask.shape} do not agree on [K, A, T, 2] / [A, T, 2] / [A, T] / [A]"
        )
    valid = valid & mask[:, None]  # [A, T]
    err = np.linalg.norm(pred - gt[None], axis=-1)  # [K, A, T]
    err = np.where(valid[None] & np.isfinite(err), err, 0.0)  # invalid steps contribute nothing
    csum = np.cumsum(err, axis=-1)  # [K, A, T]
    ccount = np.cumsum(valid, axis=-1)  # [A, T]
    out: dict[str, MetricResult] = {}
    for h in horizons_s:
        tag = f"{int(h)}s" if float(h).is_integer() else f"{h}s"
        n = int(round(h / dt))
        params = {"horizon_s": float(h), "steps": n, "unit": "m"}
        if n < 1 or n > t:
            for name in ("ade", "fde", "min_ade", "min_fde"):
                out[f"{name}_{tag}"] = MetricResult.invalid(params)
            continue
        cnt = ccount[:, n - 1]  # [A]
        ok = cnt > 0
        ade = csum[:, :, n - 1] / np.maximum(cnt, 1)[None]  # [K, A]
        fde = err[:, :, n - 1]  # [K, A]
        ok_f = valid[:, n - 1]  # [A]
        out[f"ade_{tag}"] = _mean_over(ade[0], ok, params)
        out[f"fde_{tag}"] = _mean_over(fde[0], ok_f, params)
        out[f"min_ade_{tag}"] = _mean_over(ade.min(axis=0), ok, {**params, "samples": k})
        out[f"min_fde_{tag}"] = _mean_over(fde.min(axis=0), ok_f, {**params, "samples": k})
    return out


MANOEUVRES = ("standing", "straight", "turning")  # the classes of `manoeuvre_classes`, in index order


def manoeuvre_classes(
    now_xy,  # [A, 2] m
    now_yaw,  # [A] rad
    gt_xy,  # [A, T, 2] m, steps 1..T after now
    gt_yaw,  # [A, T] rad
    gt_valid,  # [A, T] bool
    turn_rad: float = math.radians(30.0),
    still_m: float = 1.0,
) -> np.ndarray:
    """What each agent's logged future does by its last step T: index into MANOEUVRES [A] i64, -1
    where step T is invalid. `turning`: the heading at T differs from now's by more than `turn_rad`;
    `standing`: otherwise, and at T less than `still_m` from where it is now; `straight`: the rest."""
    now_xy, now_yaw = _np(now_xy, np.float64), _np(now_yaw, np.float64)
    gt_xy, gt_yaw, valid = _np(gt_xy, np.float64), _np(gt_yaw, np.float64), _np(gt_valid, bool)
    turned = np.abs(_wrap(gt_yaw[:, -1] - now_yaw)) > turn_rad  # [A]
    still = np.linalg.norm(gt_xy[:, -1] - now_xy, axis=-1) < still_m  # [A]
    cls = np.where(turned, 2, np.where(still, 0, 1))
    return np.where(valid[:, -1], cls, -1).astype(np.int64)


def move_off(
    now_xy,  # [A, 2] m
    now_speed,  # [A] m/s
    pred_xy,  # [K, A, T, 2] m, steps 1..T after now
    gt_xy,  # [A, T, 2] m
    gt_valid,  # [A, T] bool
    agent_mask,  # [A] bool
    dt: float = 0.1,
    horizon_s: float = 1.0,
    standing_mps: float = 0.3,
    moved_m: float = 0.5,
) -> dict[str, MetricResult]:
    """How often agents that stand now have moved off `horizon_s` later, in the log and in the samples.

    Over the agents of `agent_mask` slower than `standing_mps` now and valid at the horizon:
    `logged_share` / `sampled_share`, the share of them (of them x K samples) more than `moved_m`
    from where they stand; `logged_m` / `sampled_m`, their mean displacement (m). A model that
    starts standing cars later than the log does shows it here first (in closed loop, where it
    replans every step, a start that is always a little later never comes)."""
    pred = _np(pred_xy, np.float64)
    if pred.ndim == 3:
        pred = pred[None]
    gt, valid = _np(gt_xy, np.float64), _np(gt_valid, bool)
    now, speed, mask = _np(now_xy, np.float64), _np(now_speed, np.float64), _np(agent_mask, bool)
    n = int(round(horizon_s / dt))
    params = {"horizon_s": float(horizon_s), "standing_mps": standing_mps, "moved_m": moved_m}
    names = ("logged_share", "sampled_share", "logged_m", "sampled_m")
    if n < 1 or n > min(pred.shape[2], gt.shape[1]):
        return {k: MetricResult.invalid(params) for k in names}
    ok = mask & (speed < standing_mps) & valid[:, n - 1]  # [A]
    logged = np.linalg.norm(gt[:, n - 1] - now, axis=-1)  # [A] m
    sampled = np.linalg.norm(pred[:, :, n - 1] - now[None], axis=-1)  # [K, A] m
    sampled = np.where(np.isfinite(sampled), sampled, 0.0)
    return {
        "logged_share": _mean_over((logged > moved_m).astype(np.float64), ok, params),
        "sampled_share": _mean_over((sampled > moved_m).mean(0), ok, params),
        "logged_m": _mean_over(logged, ok, params),
        "sampled_m": _mean_over(sampled.mean(0), ok, params),
    }


def _mean_over(values: np.ndarray, ok: np.ndarray, params: dict[str, Any]) -> MetricResult:
    n = int(ok.sum())
    if n == 0:
        return MetricResult.invalid(params)
    return MetricResult(float(values[ok].mean()), True, n, params)


MMD_MAX_POINTS = 2000  # larger sets are subsampled (fixed seed) to this many points
MMD_SEED = 0


def _subsample(z: np.ndarray, n_max: int, seed: int) -> np.ndarray:
    if len(z) <= n_max:
        return z
    idx = np.random.default_rng(seed).choice(len(z), size=n_max, replace=False)
    return z[np.sort(idx)]


def _sq_dists(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """[N, d], [M, d] -> [N, M] squared Euclidean distances."""
    d = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * x @ y.T
    return np.maximum(d, 0.0)


def mmd(x, y, bandwidth: float | None = None) -> MetricResult:
    """Squared maximum mean discrepancy between samples x [N, d] (or [N]) and y [M, d] (or [M]).

    Gaussian kernel k(u, v) = exp(-|u - v|^2 / (2 bandwidth^2)); the biased (V-statistic) estimate
    mean k(x, x') + mean k(y, y') - 2 mean k(x, y), which is >= 0 and exactly 0 for identical sets.
    `bandwidth=None`: median heuristic, the median pairwise distance of the pooled samples (at most
    1,000 of them); a zero median (all points equal) falls back to 1.0. Rows with a non-finite
    value are dropped; sets over `MMD_MAX_POINTS` are subsampled with a fixed seed. Units: squared
    kernel units (dimensionless); the bandwidth is in the units of x.

    Returns:
        MetricResult with params {"kernel": "gaussian", "bandwidth": float, "estimator": "biased",
        "n_x": int, "n_y": int}; invalid when either set is empty.
    """
    xs = _np(x, np.float64)
    ys = _np(y, np.float64)
    xs = xs[:, None] if xs.ndim == 1 else xs.reshape(len(xs), int(np.prod(xs.shape[1:])))
    ys = ys[:, None] if ys.ndim == 1 else ys.reshape(len(ys), int(np.prod(ys.shape[1:])))
    xs = xs[np.isfinite(xs).all(1)]
    ys = ys[np.isfinite(ys).all(1)]
    params: dict[str, Any] = {"kernel": "gaussian", "estimator": "biased", "n_x": len(xs), "n_y": len(ys)}
    if len(xs) == 0 or len(ys) == 0:
        return MetricResult.invalid({**params, "bandwidth": bandwidth})
    if xs.shape[1] != ys.shape[1]:
        raise ValueError(f"mmd: x has {xs.shape[1]} dims, y has {ys.shape[1]}")
    xs = _subsample(xs, MMD_MAX_POINTS, MMD_SEED)
    ys = _subsample(ys, MMD_MAX_POINTS, MMD_SEED + 1)
    if bandwidth is None:
        pool = _subsample(np.concatenate([xs, ys]), 1000, MMD_SEED + 2)
        d = np.sqrt(_sq_dists(pool, pool)[np.triu_indices(len(pool), 1)])
        bandwidth = float(np.median(d)) if d.size else 1.0
        if not bandwidth > 0:
            bandwidth = 1.0
        params["bandwidth_rule"] = "median"
    bandwidth = float(bandwidth)
    if not bandwidth > 0:
        raise ValueError(f"mmd: bandwidth must be positive, got {bandwidth}")
    g = -0.5 / bandwidth**2
    kxx = np.exp(g * _sq_dists(xs, xs)).mean()
    kyy = np.exp(g * _sq_dists(ys, ys)).mean()
    kxy = np.exp(g * _sq_dists(xs, ys)).mean()
    value = max(float(kxx + kyy - 2.0 * kxy), 0.0)
    return MetricResult(value, True, len(xs) + len(ys), {**params, "bandwidth": bandwidth})


def _pooled(pred, gt, gt_valid, agent_mask, feat_dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Valid rows of predicted [K, A, T, (d)] and logged [A, T, (d)] values -> ([n_p, d], [n_g, d])."""
    p = _np(pred, np.float64)
    g = _np(gt, np.float64)
    m = _np(gt_valid, bool) & _np(agent_mask, bool)[:, None]  # [A, T]
    if feat_dims == 0:
        p, g = p[..., None], g[..., None]
    if p.ndim == g.ndim:  # a single sample without the K axis
        p = p[None]
    mk = np.broadcast_to(m[None], p.shape[:-1])
    return p[mk], g[m]


def speed_mmd(pred_speed, gt_speed, gt_valid, agent_mask, bandwidth: float | None = None) -> MetricResult:
    """MMD of speeds (m/s): pred_speed [K, A, T] (all samples pooled), gt_speed [A, T], gt_valid [A, T],
    agent_mask [A]. Only valid logged (agent, step) entries enter, on both sides. See `mmd`."""
    p, g = _pooled(pred_speed, gt_speed, gt_valid, agent_mask, 0)
    return mmd(p, g, bandwidth)


def heading_mmd(pred_yaw, gt_yaw, gt_valid, agent_mask, bandwidth: float | None = None) -> MetricResult:
    """MMD of headings, yaw (rad) embedded as (cos, sin) so that -pi and pi coincide: pred_yaw
    [K, A, T], gt_yaw [A, T], gt_valid [A, T], agent_mask [A]. Bandwidth in chord length. See `mmd`."""
    p, g = _pooled(pred_yaw, gt_yaw, gt_valid, agent_mask, 0)
    return mmd(
        np.concatenate([np.cos(p), np.sin(p)], 1), np.concatenate([np.cos(g), np.sin(g)], 1), bandwidth
    )


def position_mmd(pred_xy, gt_xy, gt_valid, agent_mask, bandwidth: float | None = None) -> MetricResult:
    """MMD of positions (m): pred_xy [K, A, T, 2], gt_xy [A, T, 2], gt_valid [A, T], agent_mask [A].
    See `mmd`."""
    p, g = _pooled(pred_xy, gt_xy, gt_valid, agent_mask, 2)
    return mmd(p, g, bandwidth)


# ================================================================================================
# Closed loop: boxes
# ================================================================================================

_CORNER_SIGNS = np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])  # FR, FL, RL, RR


def box_corners(xy, yaw, size) -> np.ndarray:
    """Corners of oriented boxes: xy [A, 2] m centre, yaw [A] rad, size [A, 2] (length, width) m.

    Returns:
        [A, 4, 2] m, counter-clockwise: front-right, front-left, rear-left, rear-right.
    """
    return box_offsets(yaw, size) + _np(xy, np.float64).reshape(-1, 2)[:, None, :]


def box_offsets(yaw, size) -> np.ndarray:
    """Corners of oriented boxes relative to their centres: yaw [A] rad, size [A, 2] (length, width) m
    -> [A, 4, 2] m, in `box_corners`' order (a box moved without turning: offsets + new centre)."""
    yaw = _np(yaw, np.float64).reshape(-1)
    half = 0.5 * _np(size, np.float64).reshape(-1, 2)
    c, s = np.cos(yaw), np.sin(yaw)
    local = _CORNER_SIGNS[None] * half[:, None, :]  # [A, 4, 2] box frame
    x = local[..., 0] * c[:, None] - local[..., 1] * s[:, None]
    y = local[..., 0] * s[:, None] + local[..., 1] * c[:, None]
    return np.stack([x, y], -1)


def _sat_penetration(ci, cj, yi, yj) -> np.ndarray:
    """Separating-axis test for pairs of boxes: corners [N, 4, 2], yaw [N] each.

    Returns:
        [N] the smallest interval overlap over the 4 edge normals (m): > 0 the boxes overlap and this
        is the penetration depth (minimum translation distance); <= 0 they are separated.
    """
    c, s = np.cos(yi), np.sin(yi)
    cj_, sj = np.cos(yj), np.sin(yj)
    # the 4 axes (heading and left normal of each box), x and y components [N, 4]
    ax = np.stack([c, -s, cj_, -sj], 1)
    ay = np.stack([s, c, sj, cj_], 1)
    pi = ax[:, :, None] * ci[:, None, :, 0] + ay[:, :, None] * ci[:, None, :, 1]  # [N, 4 axes, 4 corners]
    pj = ax[:, :, None] * cj[:, None, :, 0] + ay[:, :, None] * cj[:, None, :, 1]
    overlap = np.minimum(pi.max(-1), pj.max(-1)) - np.maximum(pi.min(-1), pj.min(-1))  # [N, 4]
    return overlap.min(-1)


def _box_separation(ci, cj) -> np.ndarray:
    """Distance (m) between the boundaries of separated boxes (corners [N, 4, 2] each) -> [N]:
    the minimum over the corner-to-edge distances both ways, exact for non-intersecting convex
    polygons."""
    ei_a, ei_b = ci, np.roll(ci, -1, axis=1)  # [N, 4 edges, 2]
    ej_a, ej_b = cj, np.roll(cj, -1, axis=1)
    d_ij = _point_segment_distance(ci[:, :, None], ej_a[:, None], ej_b[:, None])  # [N, 4, 4]
    d_ji = _point_segment_distance(cj[:, :, None], ei_a[:, None], ei_b[:, None])
    return np.minimum(d_ij.min((1, 2)), d_ji.min((1, 2)))


OVERLAP_EPS_M = 1e-9  # boxes that merely touch (penetration <= this) do not overlap


def pair_axes(yaw_i: np.ndarray, yaw_j: np.ndarray) -> np.ndarray:
    """The separating axes of pairs of oriented boxes (yaw [N] rad each): [N, 4, 2] unit vectors, the
    heading and left normal of box i, then of box j."""
    axes = np.empty((len(yaw_i), 4, 2))
    for k, yaw in ((0, yaw_i), (2, yaw_j)):
        c, s = np.cos(yaw), np.sin(yaw)
        axes[:, k, 0], axes[:, k, 1], axes[:, k + 1, 0], axes[:, k + 1, 1] = c, s, -s, c
    return axes


def pair_turns(axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|cos| and |sin| [N] of the angle between the headings of each pair of boxes, from their
    `pair_axes` [N, 4, 2] (what `pair_extents` needs of the axes)."""
    return np.abs((axes[:, 0] * axes[:, 2]).sum(1)), np.abs((axes[:, 1] * axes[:, 2]).sum(1))


def pair_extents(axes: np.ndarray, size_i: np.ndarray, size_j: np.ndarray,
                 turns: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:  # fmt: skip
    """[N, 4] m: half the extent of box i plus half that of box j (size [N, 2] (length, width) m) along
    each of their `pair_axes` [N, 4, 2]. It depends on the boxes' headings and sizes only, so it holds
    wherever their centres move without turning. `turns`: `pair_turns(axes)`, where the caller has them."""
    hi, hj = 0.5 * size_i, 0.5 * size_j  # [N, 2]
    cos_d, sin_d = pair_turns(axes) if turns is None else turns  # [N] each
    out = np.empty((len(axes), 4))
    out[:, 0] = hi[:, 0] + hj[:, 0] * cos_d + hj[:, 1] * sin_d  # along i's heading
    out[:, 1] = hi[:, 1] + hj[:, 0] * sin_d + hj[:, 1] * cos_d  # along i's left
    out[:, 2] = hj[:, 0] + hi[:, 0] * cos_d + hi[:, 1] * sin_d  # along j's heading
    out[:, 3] = hj[:, 1] + hi[:, 0] * sin_d + hi[:, 1] * cos_d  # along j's left
    return out


def centres_separation(d: np.ndarray, axes: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """[N] m: how far apart the boxes of each pair are, centre j - centre i = `d` [N, 2] m, with
    `pair_axes` [N, 4, 2] and `pair_extents` [N, 4]: the largest gap along any of their axes (negative:
    they overlap along every axis, by at least that much)."""
    gap = np.abs(axes[..., 0] * d[:, None, 0] + axes[..., 1] * d[:, None, 1])  # [N, 4] m
    return (gap - extents).max(1)


def centres_overlap(d: np.ndarray, axes: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """[N] bool: the boxes of each pair, centre j - centre i = `d` [N, 2] m, with `pair_axes` [N, 4, 2]
    and `pair_extents` [N, 4], overlap by more than OVERLAP_EPS_M along every axis (the separating
    axis test of `corners_overlap`, from the centres: no corners to compute)."""
    return centres_separation(d, axes, extents) < -OVERLAP_EPS_M


def corners_overlap(ci: np.ndarray, cj: np.ndarray, yi: np.ndarray, yj: np.ndarray) -> np.ndarray:
    """[N] bool: the boxes of each pair (corners [N, 4, 2] and yaw [N] each, from `box_corners`)
    overlap by more than OVERLAP_EPS_M (touching is not overlapping)."""
    return _sat_penetration(ci, cj, yi, yj) > OVERLAP_EPS_M


def box_overlaps(xy, yaw, size, radius: float | None = None) -> np.ndarray:
    """Pairs of oriented boxes that overlap (a collision), by the separating axis theorem.

    Args:
        xy: [A, 2] m, box centres. yaw: [A] rad. size: [A, 2] (length, width) m.
        radius: KD-tree search radius for candidate pairs (m); None: twice the largest half-diagonal,
            which finds every overlapping pair. Candidates are then kept only when the centre distance
            is within the sum of their own half-diagonals, then tested exactly.

    Returns:
        [N, 2] int64 agent indices (i < j), sorted; touching boxes (gap or overlap within 1e-9 m) are
        not reported.
    """
    xy = _np(xy, np.float64).reshape(-1, 2)
    yaw = _np(yaw, np.float64).reshape(-1)
    size = _np(size, np.float64).reshape(-1, 2)
    if len(xy) < 2:
        return np.zeros((0, 2), np.int64)
    half_diag = 0.5 * np.hypot(size[:, 0], size[:, 1])  # [A]
    r = 2.0 * float(half_diag.max()) if radius is None else float(radius)
    pairs = cKDTree(xy).query_pairs(r, output_type="ndarray")  # [N, 2], i < j
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    near = np.linalg.norm(xy[i] - xy[j], axis=1) <= half_diag[i] + half_diag[j]
    i, j = i[near], j[near]
    corners = box_corners(xy, yaw, size)  # [A, 4, 2]
    hit = corners_overlap(corners[i], corners[j], yaw[i], yaw[j])
    out = np.stack([i[hit], j[hit]], 1).astype(np.int64)
    return out[np.lexsort((out[:, 1], out[:, 0]))]


def collided_agents(pairs, num_agents: int) -> np.ndarray:
    """[N, 2] overlap pairs (from `box_overlaps`) -> [A] bool, the agent is in at least one."""
    hit = np.zeros(num_agents, bool)
    pairs = _np(pairs, np.int64).reshape(-1, 2)
    hit[pairs.ravel()] = True
    return hit


def _neighbours(xy: np.ndarray, k: int, upper: float) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest other agents of each agent by centre distance: ([A, k] index, [A, k] ok)."""
    a = len(xy)
    kk = min(k + 1, a)
    dist, idx = cKDTree(xy).query(xy, k=kk, distance_upper_bound=upper)
    dist, idx = dist.reshape(a, kk), idx.reshape(a, kk)
    ok = np.isfinite(dist) & (idx != np.arange(a)[:, None])
    idx = np.where(ok, idx, 0)
    return idx, ok


def distance_to_nearest_object(
    xy, yaw, size, max_distance: float = 40.0, max_neighbours: int = 8
) -> np.ndarray:
    """Signed distance (m) from each box to the nearest other box: boundary to boundary.

    Positive: the gap between the two boxes' outlines; negative: they overlap and the magnitude is
    the penetration depth (separating-axis minimum translation distance). The nearest box is looked
    for among the `max_neighbours` nearest centres within `max_distance` + the largest diagonal;
    agents with none get `max_distance` (the value is clipped to at most `max_distance`).

    Args:
        xy: [A, 2] m. yaw: [A] rad. size: [A, 2] (length, width) m.

    Returns:
        [A] float64 m.
    """
    xy = _np(xy, np.float64).reshape(-1, 2)
    yaw = _np(yaw, np.float64).reshape(-1)
    size = _np(size, np.float64).reshape(-1, 2)
    a = len(xy)
    out = np.full(a, float(max_distance))
    if a < 2:
        return out
    diag = float(np.hypot(size[:, 0], size[:, 1]).max())
    idx, ok = _neighbours(xy, max_neighbours, max_distance + diag)
    ii = np.broadcast_to(np.arange(a)[:, None], idx.shape)[ok]
    jj = idx[ok]
    corners = box_corners(xy, yaw, size)
    pen = _sat_penetration(corners[ii], corners[jj], yaw[ii], yaw[jj])
    d = np.where(pen > 0, -pen, _box_separation(corners[ii], corners[jj]))
    np.minimum.at(out, ii, d)
    return np.minimum(out, max_distance)


def time_to_collision(xy, yaw, speed, size, max_ttc_s: float = 5.0, max_neighbours: int = 16) -> np.ndarray:
    """Constant-velocity time to collision (s) with the nearest object ahead, per agent.

    In the agent's frame, another agent j is *ahead* when its centre is in front (dx > 0) and within
    a lateral corridor |dy| < (w_i + w_j) / 2 (the agent's width widened by the other's half-width).
    Of those, the nearest (smallest dx) is the one considered. Gap = dx - (l_i + l_j) / 2 (boxes taken
    as aligned with the agent); closing speed = v_i - v_j cos(yaw_j - yaw_i). TTC = gap / closing when
    closing > 0, 0 when the gap is already <= 0, and `max_ttc_s` when not closing or when nothing is
    ahead. The candidates are the `max_neighbours` nearest centres within
    max_ttc_s * 2 * max(speed) + the longest length (anything farther has TTC > max_ttc_s).

    Args:
        xy: [A, 2] m. yaw: [A] rad. speed: [A] m/s along the heading. size: [A, 2] (length, width) m.

    Returns:
        [A] float64 s in [0, max_ttc_s].
    """
    xy = _np(xy, np.float64).reshape(-1, 2)
    yaw = _np(yaw, np.float64).reshape(-1)
    v = _np(speed, np.float64).reshape(-1)
    size = _np(size, np.float64).reshape(-1, 2)
    a = len(xy)
    out = np.full(a, float(max_ttc_s))
    if a < 2:
        return out
    upper = max_ttc_s * 2.0 * float(np.abs(v).max()) + float(size[:, 0].max()) + 1e-6
    idx, ok = _neighbours(xy, max_neighbours, upper)  # [A, k]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    rel = xy[idx] - xy[:, None, :]  # [A, k, 2]
    dx = rel[..., 0] * c + rel[..., 1] * s
    dy = -rel[..., 0] * s + rel[..., 1] * c
    ahead = ok & (dx > 0) & (np.abs(dy) < 0.5 * (size[:, None, 1] + size[idx, 1]))
    if not ahead.any():
        return out
    first = np.argmin(np.where(ahead, dx, np.inf), axis=1)  # [A]
    rows = np.arange(a)
    has = ahead[rows, first]
    j = idx[rows, first]
    gap = dx[rows, first] - 0.5 * (size[:, 0] + size[j, 0])
    closing = v - v[j] * np.cos(yaw[j] - yaw)
    ttc = np.where(gap <= 0, 0.0, np.where(closing > 0, gap / np.where(closing > 0, closing, 1.0), np.inf))
    return np.where(has, np.minimum(ttc, max_ttc_s), out)


# ================================================================================================
# Closed loop: the drivable area
# ================================================================================================


def _split_segments(
    a: np.ndarray, b: np.ndarray, max_len: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split segments a-b ([N, 2] each) into pieces of at most max_len m -> (a', b', source index)."""
    length = np.linalg.norm(b - a, axis=1)
    n = np.maximum(np.ceil(length / max_len).astype(np.int64), 1)
    src = np.repeat(np.arange(len(a)), n)
    start = np.cumsum(n) - n
    k = np.arange(len(src)) - np.repeat(start, n)  # piece number within its segment
    f0 = (k / n[src])[:, None]
    f1 = ((k + 1) / n[src])[:, None]
    d = (b - a)[src]
    return a[src] + f0 * d, a[src] + f1 * d, src


def _polyline_segments(polylines) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """List of [P_i, 2] polylines -> segment starts [N, 2], ends [N, 2], polyline index [N].
    A one-point polyline becomes a zero-length segment (a disc)."""
    starts, ends, owner = [], [], []
    for i, line in enumerate(polylines):
        p = _np(line, np.float64).reshape(-1, 2)
        p = p[np.isfinite(p).all(1)]
        if len(p) == 0:
            continue
        if len(p) == 1:
            p = np.concatenate([p, p])
        starts.append(p[:-1])
        ends.append(p[1:])
        owner.append(np.full(len(p) - 1, i))
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64)
    return np.concatenate(starts), np.concatenate(ends), np.concatenate(owner)


class DrivableArea:
    """Where vehicles may be: lane strips (centre polyline +- width / 2) and junction polygons.

    Built once per network. Lane segments are split into pieces of at most `max_piece_m` so that the
    KD-tree over piece midpoints can use a small search radius (largest half-piece + largest half
    width + tolerance), then exact point-segment distances are computed on the candidates only.

    Args:
        lanes: L polylines, each [P_i, 2] m (a list, or an [L, P, 2] array; rows with non-finite
            coordinates are ignored, so NaN padding works; `lane_valid` [L, P] masks padding too).
        widths: [L] m, full lane widths.
        junctions: optional list of [N_i, 2] m polygons (closed implicitly).
        tolerance: m, slack added to width / 2 before a point counts as off-road (default 0.1).
        max_piece_m: m, longest lane piece after splitting.
        lane_valid: optional [L, P] bool for array input.
    """

    def __init__(
        self,
        lanes,
        widths,
        junctions: Sequence | None = None,
        tolerance: float = 0.1,
        max_piece_m: float = 5.0,
        lane_valid=None,
    ) -> None:
        if lane_valid is not None:
            arr = _np(lanes, np.float64)
            m = _np(lane_valid, bool)
            lanes = [arr[i][m[i]] for i in range(len(arr))]
        widths = _np(widths, np.float64).reshape(-1)
        a, b, owner = _polyline_segments(lanes)
        if len(widths) != len(lanes):
            raise ValueError(f"DrivableArea: {len(lanes)} lanes but {len(widths)} widths")
        a, b, src = _split_segments(a, b, max_piece_m)
        self.tolerance = float(tolerance)
        self.seg_a = a  # [N_s, 2] m
        self.seg_b = b  # [N_s, 2] m
        self.seg_half_width = 0.5 * widths[owner[src]] if len(src) else np.zeros(0)  # [N_s] m
        self.seg_lane = owner[src]  # [N_s] lane index
        self._seg_tree = cKDTree(0.5 * (a + b)) if len(a) else None
        self._seg_reach = (
            0.5 * float(np.linalg.norm(b - a, axis=1).max()) + float(self.seg_half_width.max())
            if len(a)
            else 0.0
        )
        # junction polygons: one Path each, a KD-tree of their centres, and their edges as segments
        polys = [_np(p, np.float64).reshape(-1, 2) for p in (junctions or [])]
        polys = [p for p in polys if len(p) >= 3]
        self._paths = [Path(p) for p in polys]
        if polys:
            centres = np.stack([p.mean(0) for p in polys])
            self._junction_radius = float(
                max(np.linalg.norm(p - c, axis=1).max() for p, c in zip(polys, centres, strict=True))
            )
            self._junction_tree = cKDTree(centres)
            ja, jb, _ = _polyline_segments([np.concatenate([p, p[:1]]) for p in polys])
            ja, jb, _ = _split_segments(ja, jb, max_piece_m)
            self._edge_a, self._edge_b = ja, jb
            self._edge_tree = cKDTree(0.5 * (ja + jb))
            self._edge_reach = 0.5 * float(np.linalg.norm(jb - ja, axis=1).max())
        else:
            self._junction_tree = None

    @property
    def num_segments(self) -> int:
        return len(self.seg_a)

    def _candidates(self, points: np.ndarray, tree: cKDTree, r: float) -> tuple[np.ndarray, np.ndarray]:
        """All (point, segment) pairs whose midpoint is within r: ([n], [n]) indices."""
        sdm = cKDTree(points).sparse_distance_matrix(tree, r, output_type="ndarray")
        return sdm["i"].astype(np.int64), sdm["j"].astype(np.int64)

    def _lane_clearance(self, points: np.ndarray, r: float) -> np.ndarray:
        """[N] min over lane pieces within reach of (distance - half width) (m); inf where none."""
        out = np.full(len(points), np.inf)
        if self._seg_tree is None or len(points) == 0:
            return out
        i, j = self._candidates(points, self._seg_tree, r)
        if len(i):
            d = _point_segment_distance(points[i], self.seg_a[j], self.seg_b[j]) - self.seg_half_width[j]
            np.minimum.at(out, i, d)
        return out

    def in_junction(self, points) -> np.ndarray:
        """[N, 2] m -> [N] bool, inside (or on the edge of) any junction polygon."""
        points = _np(points, np.float64).reshape(-1, 2)
        inside = np.zeros(len(points), bool)
        if self._junction_tree is None or len(points) == 0:
            return inside
        i, j = self._candidates(points, self._junction_tree, self._junction_radius + 1e-6)
        for poly in np.unique(j):  # only polygons near a queried point
            pts = i[j == poly]
            inside[pts] |= self._paths[poly].contains_points(points[pts], radius=1e-9)
        return inside

    def offroad(self, points) -> np.ndarray:
        """[N, 2] m -> [N] bool: farther than width / 2 + tolerance from every lane piece AND outside
        every junction polygon."""
        points = _np(points, np.float64).reshape(-1, 2)
        on = self._lane_clearance(points, self._seg_reach + self.tolerance) <= self.tolerance
        off = ~on
        if off.any() and self._junction_tree is not None:
            off[off] = ~self.in_junction(points[off])
        return off

    def boxes_offroad(self, xy, yaw, size) -> np.ndarray:
        """Boxes xy [A, 2] m, yaw [A] rad, size [A, 2] (length, width) m -> [A] bool, any corner
        off-road."""
        corners = box_corners(xy, yaw, size)  # [A, 4, 2]
        return self.offroad(corners.reshape(-1, 2)).reshape(-1, 4).any(1)

    def signed_distance(self, points, max_distance: float = 40.0) -> np.ndarray:
        """Signed distance (m) from points [N, 2] to the road edge: negative on the road, positive off.

        Off the road: the distance to the nearest lane strip or junction polygon (exact up to the
        strips being capsules around pieces). On the road: minus the depth inside the lane strip or
        junction that contains the point most deeply; inside a lane next to another lane this is a
        lower bound of the true depth in their union (the shared border counts as an edge).
        Clipped to [-max_distance, max_distance]; points with nothing within max_distance get
        +max_distance. The tolerance is not applied here.
        """
        points = _np(points, np.float64).reshape(-1, 2)
        d = self._lane_clearance(points, self._seg_reach + max_distance)
        if self._junction_tree is not None and len(points):
            e = np.full(len(points), np.inf)
            i, j = self._candidates(points, self._edge_tree, self._edge_reach + max_distance)
            if len(i):
                np.minimum.at(e, i, _point_segment_distance(points[i], self._edge_a[j], self._edge_b[j]))
            e = np.where(self.in_junction(points), -e, e)
            d = np.minimum(d, e)
        d = np.where(np.isfinite(d), d, max_distance)
        return np.clip(d, -max_distance, max_distance)


def distance_to_road_edge(area: DrivableArea, xy, yaw, size, max_distance: float = 40.0) -> np.ndarray:
    """Signed distance to the road edge (m) of each box: the largest `area.signed_distance` over its
    four corners (so > 0 means some corner is off the road). xy [A, 2], yaw [A], size [A, 2] -> [A]."""
    corners = box_corners(xy, yaw, size)
    return area.signed_distance(corners.reshape(-1, 2), max_distance).reshape(-1, 4).max(1)


# ================================================================================================
# Closed loop: signals and rates
# ================================================================================================


def red_light_crossings(prev_xy, xy, stop_lines, direction, state) -> np.ndarray:
    """Agents whose step prev_xy -> xy crosses a red stop line in the driving direction (pure).

    A stop line a-b (with a driving direction d) splits the plane into "before" (the side d points
    away from) and "after". A step crosses the line when prev is strictly before, the new position
    is on the line or after, and the step's path meets the line segment itself. The half-open test
    makes a vehicle that stops exactly on the line, or creeps on past it, count once: the next step
    starts on/after the line. Crossing backwards (after -> before) never counts. Only lines whose
    state is RED (1) are tested; the caller sums the rows over steps for a count.

    Args:
        prev_xy: [A, 2] m, reference point of each agent (the front bumper, conventionally) at the
            previous step. xy: [A, 2] m, the same point now.
        stop_lines: [S, 2, 2] m, endpoints of each stop line.
        direction: [S] rad lane heading, or [S, 2] a driving-direction vector (any length).
        state: [S] int, SignalState (0 off, 1 red, 2 yellow, 3 green).

    Returns:
        [N, 2] int64 rows (agent index, stop-line index), sorted.
    """
    p = _np(prev_xy, np.float64).reshape(-1, 2)
    q = _np(xy, np.float64).reshape(-1, 2)
    lines = _np(stop_lines, np.float64).reshape(-1, 2, 2)
    direction = _np(direction, np.float64)
    dvec = (
        np.stack([np.cos(direction), np.sin(direction)], -1)
        if direction.ndim == 1
        else direction.reshape(-1, 2)
    )
    red = np.flatnonzero(_np(state, np.int64).reshape(-1) == RED)
    empty = np.zeros((0, 2), np.int64)
    if len(red) == 0 or len(p) == 0:
        return empty
    a, b, dv = lines[red, 0], lines[red, 1], dvec[red]
    mid = 0.5 * (a + b)
    reach = (
        0.5 * float(np.linalg.norm(b - a, axis=1).max()) + float(np.linalg.norm(q - p, axis=1).max()) + 1e-6
    )
    sdm = cKDTree(p).sparse_distance_matrix(cKDTree(mid), reach, output_type="ndarray")
    i, s = sdm["i"].astype(np.int64), sdm["j"].astype(np.int64)
    if len(i) == 0:
        return empty
    ab = b[s] - a[s]
    normal = np.stack([-ab[:, 1], ab[:, 0]], 1)
    normal *= np.sign(np.einsum("nd,nd->n", normal, dv[s]))[:, None]  # points "after"
    sp = np.einsum("nd,nd->n", p[i] - a[s], normal)
    sq = np.einsum("nd,nd->n", q[i] - a[s], normal)
    cross = (sp < 0) & (sq >= 0)
    # where the step meets the line's supporting line, and whether that is within the segment
    f = sp / np.where(cross, sp - sq, 1.0)
    hit = p[i] + f[:, None] * (q[i] - p[i])
    den = np.einsum("nd,nd->n", ab, ab)
    t = np.einsum("nd,nd->n", hit - a[s], ab) / np.where(den > 0, den, 1.0)
    cross &= (t >= 0) & (t <= 1)
    out = np.stack([i[cross], red[s[cross]]], 1)
    return out[np.lexsort((out[:, 1], out[:, 0]))].astype(np.int64)


def rate_per_1000_vkm(count, vehicle_km) -> MetricResult:
    """Events per 1,000 vehicle-km: count (events) / vehicle_km (km) * 1000. Invalid when no distance
    was driven (vehicle_km <= 0 or not finite). `count` is the number of events."""
    n = float(count)
    vkm = float(vehicle_km)
    params = {"vehicle_km": vkm, "unit": "events per 1000 vehicle-km"}
    if not (vkm > 0 and math.isfinite(vkm)):
        return MetricResult(float("nan"), False, int(n), params)
    return MetricResult(n / vkm * 1000.0, True, int(n), params)


# ================================================================================================
# Realism (WOSAC style)
# ================================================================================================


def kinematic_features(xy, yaw, valid, dt: float = 0.1) -> dict[str, np.ndarray]:
    """Per-step kinematic features by central differences, NaN where not computable.

    Args:
        xy: [..., T, 2] m. yaw: [..., T] rad. valid: [..., T] bool. dt: s.

    Returns:
        dict linear_speed (m/s), linear_acceleration (m/s^2), angular_speed (rad/s),
        angular_acceleration (rad/s^2), each [..., T]. Speed at t uses t-1 and t+1 (so it needs both
        valid); acceleration differences the speed the same way (t-2..t+2). The first/last steps are
        NaN. NaN entries count as invalid in `realism_scores`.
    """
    xy = _np(xy, np.float64)
    yaw = _np(yaw, np.float64)
    valid = _np(valid, bool)

    def central(x: np.ndarray, ok: np.ndarray, wrap: bool = False) -> tuple[np.ndarray, np.ndarray]:
        d = x[..., 2:] - x[..., :-2]
        d = _wrap(d) if wrap else d
        pad = np.full(x.shape[:-1] + (1,), np.nan)
        out = np.concatenate([pad, d / (2 * dt), pad], -1)
        okc = np.concatenate([pad.astype(bool), ok[..., 2:] & ok[..., :-2], pad.astype(bool)], -1)
        return np.where(okc, out, np.nan), okc

    vel = [central(xy[..., c], valid)[0] for c in range(2)]
    speed = np.hypot(vel[0], vel[1])
    speed_ok = np.isfinite(speed)
    accel, _ = central(np.where(speed_ok, speed, 0.0), speed_ok)
    yaw_rate, yr_ok = central(yaw, valid, wrap=True)
    yaw_acc, _ = central(np.where(yr_ok, yaw_rate, 0.0), yr_ok)
    return {
        "linear_speed": speed,
        "linear_acceleration": accel,
        "angular_speed": yaw_rate,
        "angular_acceleration": yaw_acc,
    }


@dataclasses.dataclass(frozen=True)
class HistogramSpec:
    """One histogram feature of the realism score.

    Attributes:
        bins: number of equal-width bins over [min_val, max_val]; values outside are clipped in.
        min_val / max_val: range, in the feature's unit.
        weight: its weight in the meta score.
    """

    bins: int
    min_val: float
    max_val: float
    weight: float


@dataclasses.dataclass(frozen=True)
class RealismConfig:
    """Bins, ranges and weights of the WOSAC-style realism score.

    Weights are those of WOSAC 2023 (0.09 per histogram feature, 0.18 for each Bernoulli term; they
    sum to 0.99, and `meta` divides by the sum of the weights of the valid terms). Ranges are WOSAC
    2023's except the angular ones, where 2023's +-31.5 puts nearly every vehicle in one bin; those
    use WOSAC 2024's (+-0.628 rad/s, +-3.14 rad/s^2, 11 bins).

    Attributes:
        linear_speed: m/s. linear_acceleration: m/s^2. angular_speed: rad/s (yaw rate).
        angular_acceleration: rad/s^2. distance_to_nearest_object: m, signed (negative overlap).
        time_to_collision: s. distance_to_road_edge: m, signed (negative on the road).
        collision_weight / offroad_weight: weights of the Bernoulli terms.
        smoothing: additive (Laplace) pseudo-count added to every histogram bin (WOSAC: 0.1).
        bernoulli_smoothing: pseudo-count for the two Bernoulli bins (WOSAC's default 0.001).
    """

    linear_speed: HistogramSpec = HistogramSpec(10, 0.0, 35.0, 0.09)
    linear_acceleration: HistogramSpec = HistogramSpec(10, -15.0, 15.0, 0.09)
    angular_speed: HistogramSpec = HistogramSpec(11, -0.628, 0.628, 0.09)
    angular_acceleration: HistogramSpec = HistogramSpec(11, -3.14, 3.14, 0.09)
    distance_to_nearest_object: HistogramSpec = HistogramSpec(10, -5.0, 40.0, 0.09)
    time_to_collision: HistogramSpec = HistogramSpec(10, 0.0, 5.0, 0.09)
    distance_to_road_edge: HistogramSpec = HistogramSpec(10, -20.0, 40.0, 0.09)
    collision_weight: float = 0.18
    offroad_weight: float = 0.18
    smoothing: float = 0.1
    bernoulli_smoothing: float = 0.001

    def histograms(self) -> dict[str, HistogramSpec]:
        """Feature name -> spec, in a fixed order."""
        return {n: getattr(self, n) for n in REALISM_FEATURES}


REALISM_FEATURES = (
    "linear_speed",
    "linear_acceleration",
    "angular_speed",
    "angular_acceleration",
    "distance_to_nearest_object",
    "time_to_collision",
    "distance_to_road_edge",
)


def _histogram_log_likelihood(
    spec: HistogramSpec, smoothing: float, sim: np.ndarray, log: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-agent histograms of sim [K, A, T] pooled over K and valid T; log-likelihood of log [A, T].

    Returns ([A, T] log-likelihood, [A, T] bool where it counts)."""
    k, a, t = sim.shape
    edges_span = spec.max_val - spec.min_val

    def bin_of(x: np.ndarray) -> np.ndarray:
        b = np.floor((np.clip(x, spec.min_val, spec.max_val) - spec.min_val) / edges_span * spec.bins)
        return np.clip(np.nan_to_num(b), 0, spec.bins - 1).astype(np.int64)

    sim_ok = valid[None] & np.isfinite(sim)  # [K, A, T]
    flat = (np.arange(a)[None, :, None] * spec.bins + bin_of(sim))[sim_ok]
    counts = np.bincount(flat, minlength=a * spec.bins).reshape(a, spec.bins).astype(np.float64)
    probs = (counts + smoothing) / (counts.sum(1, keepdims=True) + spec.bins * smoothing)  # [A, bins]
    log_ok = valid & np.isfinite(log)
    ll = np.log(probs[np.arange(a)[:, None], bin_of(log)])  # [A, T]
    return ll, log_ok


def _bernoulli_log_likelihood(smoothing: float, sim: np.ndarray, log: np.ndarray) -> np.ndarray:
    """sim [K, A] bool, log [A] bool -> [A] log P(log value) under the smoothed rollout frequency."""
    k = sim.shape[0]
    p_true = (sim.sum(0) + smoothing) / (k + 2 * smoothing)
    return np.log(np.where(log, p_true, 1.0 - p_true))


def realism_scores(
    sim_features: Mapping[str, Any],  # name -> [K, A, T]
    log_features: Mapping[str, Any],  # name -> [A, T]
    sim_collision,  # [K, A] bool, the agent collided at least once in rollout k
    log_collision,  # [A] bool
    sim_offroad,  # [K, A] bool
    log_offroad,  # [A] bool
    valid,  # [A, T] bool, the logged agent exists at that step (and is evaluated)
    config: RealismConfig | None = None,
) -> dict[str, MetricResult]:
    """WOSAC-style likelihood of the logged behaviour under the simulated (rollout) distribution.

    Histogram features (`REALISM_FEATURES`; any subset present in both dicts is scored): for each
    agent, the simulated values of all K rollouts and all valid steps are pooled into one histogram
    (`config`'s bins over [min, max], values clipped in, + `smoothing` per bin); each valid logged
    (agent, step) value is scored by the log-probability of its bin; the feature score is
    exp(mean log-likelihood over the valid (agent, step) pairs), in (0, 1]. NaN entries are invalid
    (e.g. the ends of `kinematic_features`). Collision and off-road: per agent with any valid step,
    P(log value) under the rollouts' smoothed frequency; score = exp(mean log-likelihood over those
    agents). `meta` = sum(w * score) / sum(w) over the valid terms.

    Returns:
        dict name -> MetricResult (value in (0, 1], higher is more realistic) for each scored feature,
        "collision_indication", "offroad_indication" and "meta"; `meta.params` holds the bins, ranges,
        weights and smoothing used, and each feature's own params its spec.
    """
    cfg = config or RealismConfig()
    valid = _np(valid, bool)
    a, t = valid.shape
    specs = cfg.histograms()
    out: dict[str, MetricResult] = {}
    weights: dict[str, float] = {}
    for name, spec in specs.items():
        if name not in sim_features or name not in log_features:
            continue
        sim = _np(sim_features[name], np.float64)
        log = _np(log_features[name], np.float64)
        if sim.ndim != 3 or sim.shape[1:] != (a, t) or log.shape != (a, t):
            raise ValueError(
                f"realism_scores: {name}: sim {sim.shape} / log {log.shape}, expected [K, {a}, {t}] / [{a}, {t}]"
            )
        ll, ok = _histogram_log_likelihood(spec, cfg.smoothing, sim, log, valid)
        params = {"bins": spec.bins, "min": spec.min_val, "max": spec.max_val, "weight": spec.weight,
                  "smoothing": cfg.smoothing, "rollouts": sim.shape[0]}  # fmt: skip
        n = int(ok.sum())
        out[name] = (
            MetricResult(float(np.exp(ll[ok].mean())), True, n, params) if n else MetricResult.invalid(params)
        )
        weights[name] = spec.weight
    agent_ok = valid.any(1)  # [A]
    for name, sim_b, log_b, w in (
        ("collision_indication", sim_collision, log_collision, cfg.collision_weight),
        ("offroad_indication", sim_offroad, log_offroad, cfg.offroad_weight),
    ):
        params = {"estimator": "bernoulli", "smoothing": cfg.bernoulli_smoothing, "weight": w}
        if sim_b is None or log_b is None:
            continue
        sim_b = _np(sim_b, bool).reshape(-1, a)
        log_b = _np(log_b, bool).reshape(a)
        n = int(agent_ok.sum())
        if n == 0 or sim_b.shape[0] == 0:
            out[name] = MetricResult.invalid(params)
        else:
            ll = _bernoulli_log_likelihood(cfg.bernoulli_smoothing, sim_b, log_b)
            out[name] = MetricResult(
                float(np.exp(ll[agent_ok].mean())), True, n, {**params, "rollouts": sim_b.shape[0]}
            )
        weights[name] = w
    used = {n: w for n, w in weights.items() if out[n].valid}
    meta_params = {
        "weights": weights,
        "features": {
            n: {"bins": s.bins, "min": s.min_val, "max": s.max_val} for n, s in specs.items() if n in weights
        },
        "smoothing": cfg.smoothing,
        "bernoulli_smoothing": cfg.bernoulli_smoothing,
        "estimator": "per-agent histogram over K rollouts x T steps (independent timesteps)",
        "aggregation": "exp(mean log-likelihood over valid (agent, step)); meta = weighted mean",
    }
    total = sum(used.values())
    if not used or total <= 0:
        out["meta"] = MetricResult.invalid(meta_params)
    else:
        value = sum(w * out[n].value for n, w in used.items()) / total
        out["meta"] = MetricResult(float(value), True, len(used), meta_params)
    return out
