"""Shared helpers of the data importers (Waymo, GPUDrive, CommonRoad): lane resampling, the
source-neutral `RawScene`, cutting it into history/future windows and writing shards + manifest.

Every importer parses its source into `RawScene`s (map coordinates, float64, full time axis) and
hands them to `write_scenes`, which turns each scene into one shard (`model.data.shards` format)
plus a small `<shard>.meta.json` sidecar (scene id, agent and lane ids, lane connectivity, which
the fixed shard format has no room for), and writes `manifest.json`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from model.data.shards import SHARD_FORMAT, write_manifest, write_shard
from model.scene import (
    LANE_ATTR_DIM,
    LANE_ATTR_SPEED,
    LANE_ATTR_WIDTH,
    NUM_AGENT_TYPES,
    T_FUTURE,
    T_HISTORY,
    AgentType,
)

log = logging.getLogger(__name__)

LANE_POINTS = 16  # P, points per lane piece
LANE_SPACING_M = 2.0  # distance between resampled points
DEFAULT_LANE_WIDTH_M = 3.5
TRUCK_BUS_LENGTH_M = 7.0  # a "vehicle" longer than this is a truck or bus
MPH_TO_MPS = 0.44704

WAYMO_LICENCE = (
    "Waymo Open Dataset terms of use (https://waymo.com/open/terms): non-commercial research use only; "
    "no redistribution of the data or of models/weights trained on it. Do not ship these shards."
)
COMMONROAD_LICENCE = (
    "CommonRoad scenarios: BSD-3-Clause (see the LICENSE shipped with the scenarios); the NGSIM "
    "trajectories in them are public data of the US Department of Transportation."
)


class DataImportError(ValueError):
    """A source file that cannot be imported (missing, malformed, unsupported); one-line message."""

    def __init__(self, path: str | Path, why: str) -> None:
        super().__init__(f"{path}: {why}")
        self.path = str(path)


# ---- lanes ------------------------------------------------------------------------------------
def resample_polylines(
    polylines: Sequence[np.ndarray], spacing: float = LANE_SPACING_M, points: int = LANE_POINTS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample polylines at a fixed arc-length spacing and cut them into pieces of `points` points.

    Vectorised over all polylines at once: one global arc-length axis (polylines laid end to end with
    a 1 m gap so it stays increasing) and one `np.interp` per coordinate. Each polyline gets samples at
    0, spacing, 2*spacing, ... and always one at its end; consecutive pieces share their boundary sample.
    Polylines with fewer than 2 points or no length are dropped.

    Args:
        polylines: N arrays [P_i, >=2] (only x, y are used), in driving order.
        spacing: metres between samples.
        points: P, samples per piece.
    Returns:
        xy [L, P, 2] f64 (0 where invalid), valid [L, P] bool, source [L] i64 (polyline index).
    """
    if points < 2 or spacing <= 0:
        raise ValueError(f"resample_polylines: points={points}, spacing={spacing}")
    keep = [i for i, p in enumerate(polylines) if len(p) >= 2]
    if not keep:
        return np.zeros((0, points, 2)), np.zeros((0, points), bool), np.zeros(0, np.int64)
    shapes = [np.asarray(polylines[i], np.float64)[:, :2] for i in keep]
    n_pts = np.array([len(s) for s in shapes], np.int64)
    pts = np.concatenate(shapes)  # [M, 2]
    first = np.concatenate([[0], np.cumsum(n_pts)[:-1]])
    last = first + n_pts - 1
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)  # [M-1]
    seg[last[:-1]] = 1.0  # gap between polylines keeps the global axis increasing
    cum = np.concatenate([[0.0], np.cumsum(seg)])  # [M]
    length = cum[last] - cum[first]
    ok = length > 1e-3
    n_samples = np.floor(length / spacing + 1e-9).astype(np.int64) + 1
    n_samples += (n_samples - 1) * spacing < length - 1e-6  # the end point
    n_pieces = np.where(ok, np.maximum(1, np.ceil((n_samples - 1) / (points - 1))).astype(np.int64), 0)
    src = np.repeat(np.arange(len(shapes)), n_pieces)  # [L]
    j = np.arange(len(src)) - np.repeat(np.cumsum(n_pieces) - n_pieces, n_pieces)  # piece index
    k = j[:, None] * (points - 1) + np.arange(points)[None, :]  # [L, P] sample index
    valid = k < n_samples[src][:, None]
    s = np.minimum(k * spacing, length[src][:, None]) + cum[first[src]][:, None]
    xy = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=-1)
    xy[~valid] = 0.0
    return xy, valid, np.asarray(keep, np.int64)[src]


def lane_attr_rows(
    n: int,
    speed_mps: np.ndarray | float = 0.0,
    width_m: np.ndarray | float = DEFAULT_LANE_WIDTH_M,
    internal: np.ndarray | bool = False,
    allows: np.ndarray | None = None,
) -> np.ndarray:
    """[n, LANE_ATTR_DIM] f32 lane attributes (speed 0 = unknown; `allows` [n, NUM_AGENT_TYPES])."""
    attr = np.zeros((n, LANE_ATTR_DIM), np.float32)
    internal = np.broadcast_to(np.asarray(internal, bool), (n,))
    attr[:, 0] = ~internal
    attr[:, 1] = internal
    if allows is None:
        allows = np.broadcast_to(vehicle_lane_allows(), (n, NUM_AGENT_TYPES))
    attr[:, 2 : 2 + NUM_AGENT_TYPES] = allows
    attr[:, LANE_ATTR_SPEED] = np.broadcast_to(np.nan_to_num(np.asarray(speed_mps, np.float64)), (n,))
    attr[:, LANE_ATTR_WIDTH] = np.broadcast_to(np.asarray(width_m, np.float64), (n,))
    return attr


def vehicle_lane_allows() -> np.ndarray:
    """A road lane: everything but pedestrians (PASSENGER, TRUCK_BUS, MOTORCYCLE, BICYCLE)."""
    a = np.ones(NUM_AGENT_TYPES, bool)
    a[-1] = False  # AgentType.PEDESTRIAN is the last class
    return a


def agent_size_and_type(length: np.ndarray, width: np.ndarray, valid: np.ndarray, current: int,
                        kind: str) -> tuple[float, float, int]:  # fmt: skip
    """(length, width) at the current step (else the median over valid steps) and the AgentType."""
    if 0 <= current < len(valid) and valid[current]:
        ln, wd = float(length[current]), float(width[current])
    elif valid.any():
        ln, wd = float(np.median(length[valid])), float(np.median(width[valid]))
    else:
        ln, wd = 0.0, 0.0
    if kind == "vehicle":
        t = AgentType.TRUCK_BUS if ln > TRUCK_BUS_LENGTH_M else AgentType.PASSENGER
    else:
        t = {"pedestrian": AgentType.PEDESTRIAN, "cyclist": AgentType.BICYCLE}[kind]
    return ln, wd, int(t)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ---- scenes -----------------------------------------------------------------------------------
@dataclasses.dataclass
class RawScene:
    """One scene as parsed from a source, in map coordinates over its whole time axis (T steps).

    agent arrays: xy [A, T, 2] f64, yaw [A, T] (rad CCW from +x), speed [A, T] (m/s), valid [A, T],
    size [A, 2] (length, width m), agent_type [A] (`AgentType`), agent_ids [A].
    lanes: N centre-line polylines [P_i, 2] in driving order, lane_ids [N], lane_attr [N, LANE_ATTR_DIM]
    (before resampling), lane_next {lane id: [successor lane ids]} where the source has links.
    signals: signal_xy [S, 2] stop points, signal_state [S, T] `SignalState`, signal_lane [S] lane ids.
    currents: time indices of "now" for the windows to cut (each gets T_HISTORY steps up to it).
    """

    scene_id: str
    source: str
    dt: float
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    valid: np.ndarray
    size: np.ndarray
    agent_type: np.ndarray
    agent_ids: list
    lanes: list[np.ndarray]
    lane_ids: list
    lane_attr: np.ndarray
    lane_next: dict
    signal_xy: np.ndarray
    signal_state: np.ndarray
    signal_lane: list
    currents: list[int]
    extra: dict = dataclasses.field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return int(self.xy.shape[1])


def window_arrays(scene: RawScene, t_history: int = T_HISTORY, t_future: int = T_FUTURE) -> dict:
    """The shard arrays (see `model.data.shards`) of `scene`: one window per entry of `currents`.

    Each window keeps the agents valid at some history step (an agent that only appears in the future
    cannot be conditioned on); `predicted` = valid at the current step. Steps outside the scene are
    invalid. The scene frame's origin is the mean of the valid current positions of the first window.
    """
    a_all, t_all = scene.valid.shape
    if not scene.currents:
        raise ValueError(f"{scene.source}: scene {scene.scene_id} has no windows")
    c0 = scene.currents[0]
    now0 = scene.valid[:, c0] if 0 <= c0 < t_all else np.zeros(a_all, bool)
    if now0.any():
        origin = scene.xy[now0, c0].mean(axis=0)
    elif scene.valid.any():
        origin = scene.xy[scene.valid].mean(axis=0)
    else:
        origin = np.zeros(2)
    origin = np.asarray(origin, np.float64)

    state = np.zeros((a_all, t_all, 4), np.float64)
    state[..., :2] = scene.xy - origin
    state[..., 2] = wrap_angle(scene.yaw)
    state[..., 3] = scene.speed
    state[~scene.valid] = 0.0

    def take(arr: np.ndarray, idx: np.ndarray, fill) -> np.ndarray:
        inside = (idx >= 0) & (idx < t_all)
        out = arr[:, np.clip(idx, 0, max(t_all - 1, 0))]
        out[:, ~inside] = fill
        return out

    wins = []
    for c in scene.currents:
        hist_idx = np.arange(c - t_history + 1, c + 1)
        fut_idx = np.arange(c + 1, c + 1 + t_future)
        h_valid = take(scene.valid, hist_idx, False)
        keep = np.flatnonzero(h_valid.any(axis=1))
        wins.append((c, keep, hist_idx, fut_idx))
    n_a = max([len(k) for _, k, _, _ in wins] + [0])
    w_n, s_n = len(wins), len(scene.signal_lane)
    out = {
        "agent_state": np.zeros((w_n, n_a, t_history, 4), np.float32),
        "agent_valid": np.zeros((w_n, n_a, t_history), bool),
        "agent_size": np.zeros((w_n, n_a, 2), np.float32),
        "agent_type": np.zeros((w_n, n_a), np.int64),
        "predicted": np.zeros((w_n, n_a), bool),
        "future_state": np.zeros((w_n, n_a, t_future, 4), np.float32),
        "future_valid": np.zeros((w_n, n_a, t_future), bool),
        "signal_state": np.zeros((w_n, s_n, t_history), np.int64),
        "num_agents": np.zeros(w_n, np.int64),
    }
    agent_index = []
    for w, (_c, keep, hist_idx, fut_idx) in enumerate(wins):
        n = len(keep)
        sub_valid, sub_state = scene.valid[keep], state[keep]
        out["agent_valid"][w, :n] = take(sub_valid, hist_idx, False)
        out["agent_state"][w, :n] = take(sub_state, hist_idx, 0.0)
        out["future_valid"][w, :n] = take(sub_valid, fut_idx, False)
        out["future_state"][w, :n] = take(sub_state, fut_idx, 0.0)
        out["agent_size"][w, :n] = scene.size[keep]
        out["agent_type"][w, :n] = scene.agent_type[keep]
        out["predicted"][w, :n] = out["agent_valid"][w, :n, -1]
        out["num_agents"][w] = n
        if s_n:
            out["signal_state"][w] = take(scene.signal_state, hist_idx, 0)
        agent_index.append(keep.tolist())

    xy, valid, src = resample_polylines(scene.lanes)
    xy = xy - origin
    xy[~valid] = 0.0
    out.update(
        origin=origin,
        lane_xy=xy.astype(np.float32),
        lane_valid=valid,
        lane_attr=scene.lane_attr[src] if len(src) else np.zeros((0, LANE_ATTR_DIM), np.float32),
        signal_xy=(scene.signal_xy - origin).astype(np.float32).reshape(s_n, 2),
        signal_valid=np.ones(s_n, bool),
    )
    out["_piece_lane"] = src
    out["_agent_index"] = agent_index
    return out


# ---- writing ----------------------------------------------------------------------------------
def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[:80] or "scene"


class _Stats:
    """Running sums over valid history+future states (scene frame) for the manifest's stats."""

    def __init__(self) -> None:
        self.n = 0
        self.s = np.zeros(4)
        self.s2 = np.zeros(4)
        self.speed_max = 0.0
        self.size_s = np.zeros(2)
        self.size_n = 0
        self.types = np.zeros(NUM_AGENT_TYPES, np.int64)

    def add(self, arrays: dict) -> None:
        for st, va in (("agent_state", "agent_valid"), ("future_state", "future_valid")):
            x = arrays[st][arrays[va]].astype(np.float64)
            self.n += len(x)
            self.s += x.sum(0)
            self.s2 += (x**2).sum(0)
            if len(x):
                self.speed_max = max(self.speed_max, float(x[:, 3].max()))
        for w, n in enumerate(arrays["num_agents"]):
            self.size_s += arrays["agent_size"][w, :n].sum(0)
            self.size_n += int(n)
            self.types += np.bincount(arrays["agent_type"][w, :n], minlength=NUM_AGENT_TYPES)

    def as_dict(self) -> dict:
        mean = self.s / max(self.n, 1)
        std = np.sqrt(np.maximum(self.s2 / max(self.n, 1) - mean**2, 0.0))
        return {
            "valid_states": int(self.n),
            "state_mean": [round(float(v), 4) for v in mean],  # x, y, yaw, speed
            "state_std": [round(float(v), 4) for v in std],
            "speed_max": round(self.speed_max, 3),
            "size_mean": [round(float(v), 4) for v in self.size_s / max(self.size_n, 1)],
            "agents_by_type": self.types.tolist(),
        }


def write_scenes(
    scenes: Iterable[RawScene], out_dir: Path, source: str, licence: str, files: Sequence[Path],
    counts: dict | None = None,
) -> dict:  # fmt: skip
    """Write one shard (+ meta sidecar) per scene and the manifest; returns the manifest.

    Scenes whose windows have no valid future at all (e.g. 11-step Waymo scenes) are written but
    listed under `history_only` instead of `shards`, so training never reads them; the counts still
    include them.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stats = _Stats()
    shards, history_only = [], []
    c = {"scenes": 0, "windows": 0, "windows_full_future": 0, "agents": 0, "predicted": 0,
         "lane_pieces": 0, "signals": 0, "history_only_scenes": 0}  # fmt: skip
    for i, scene in enumerate(scenes):
        if not scene.currents:
            raise DataImportError(scene.source, f"scene {scene.scene_id}: {scene.num_steps} steps, need at "
                                  f"least {T_HISTORY} (the history up to the current step)")  # fmt: skip
        arrays = window_arrays(scene)
        piece_lane = arrays.pop("_piece_lane")
        agent_index = arrays.pop("_agent_index")
        name = f"{i:05d}_{_safe(scene.scene_id)}"
        entry = write_shard(out_dir / f"{name}.npz", scene.dt, **arrays)
        meta = {
            "scene_id": scene.scene_id, "source": scene.source, "steps": scene.num_steps,
            "currents": list(map(int, scene.currents)), "dt": scene.dt,
            "agent_ids": [[_jsonable(scene.agent_ids[k]) for k in keep] for keep in agent_index],
            "lane_ids": [_jsonable(x) for x in scene.lane_ids],
            "piece_lane": piece_lane.tolist(),
            "lane_next": {str(k): [_jsonable(x) for x in v] for k, v in scene.lane_next.items()},
            "signal_lane": [_jsonable(x) for x in scene.signal_lane],
            **{k: _jsonable(v) for k, v in scene.extra.items()},
        }  # fmt: skip
        (out_dir / f"{name}.meta.json").write_text(json.dumps(meta, sort_keys=True) + "\n")
        entry.update(
            scene_id=scene.scene_id, source=scene.source, steps=scene.num_steps, meta=f"{name}.meta.json"
        )
        has_future = bool(arrays["future_valid"].any())
        (shards if has_future else history_only).append(entry)
        c["scenes"] += 1
        c["history_only_scenes"] += not has_future
        c["windows"] += entry["windows"]
        c["windows_full_future"] += int((arrays["future_valid"][:, :, -1] & arrays["predicted"]).any(1).sum())
        c["agents"] += int(arrays["num_agents"].sum())
        c["predicted"] += int(arrays["predicted"].sum())
        c["lane_pieces"] += entry["lanes"]
        c["signals"] += entry["signals"]
        if has_future:
            stats.add(arrays)
        log.debug("%s: scene %s -> %s (%d agents, %d lane pieces)", scene.source, scene.scene_id,
                  entry["file"], entry["agents"], entry["lanes"])  # fmt: skip
    c.update(counts or {})
    manifest = {
        "source": source,
        "licence": licence,
        "source_files": [{"path": str(Path(f).resolve()), "sha256": file_sha256(Path(f))} for f in files],
        "shards": shards,
        "history_only": history_only,
        "counts": c,
        "stats": stats.as_dict(),
        "t_history": T_HISTORY,
        "t_future": T_FUTURE,
        "lane_points": LANE_POINTS,
        "lane_spacing_m": LANE_SPACING_M,
    }
    write_manifest(out_dir, manifest)
    log.info("%s: %d scenes (%d history-only), %d windows -> %s", source, c["scenes"],
             c["history_only_scenes"], c["windows"], out_dir)  # fmt: skip
    return {"format": SHARD_FORMAT, **manifest}


def _jsonable(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return v


def default_currents(num_steps: int, stride: int | None = None, current: int = T_HISTORY - 1) -> list[int]:
    """The "now" of each window to cut: one at `current` when the scene reaches it (else none), or with
    `stride`, one every `stride` steps from there while a future step is left (the later windows'
    futures end with the scene: their missing steps are invalid)."""
    currents = list(range(current, num_steps - 1, stride)) if stride else []
    return currents or ([current] if num_steps > current else [])
