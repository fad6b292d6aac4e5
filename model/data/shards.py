"""Training shards: numpy `.npz` files (no pickle) of windows that share one map, plus a manifest.

One shard holds W windows from one source map (a SUMO network, a Waymo scene, a CommonRoad
scenario), all in that map's scene frame. Keys of a shard (axes: W windows, A agents, T_h history,
T_f future, L lane pieces, P points, S signals):

    origin        [2] f64       network/map coordinates (m) of the scene frame
    lane_xy       [L, P, 2] f32 lane_valid [L, P] bool  lane_attr [L, LANE_ATTR_DIM] f32
    signal_xy     [S, 2] f32    signal_valid [S] bool
    agent_state   [W, A, T_h, 4] f32   agent_valid [W, A, T_h] bool
    agent_size    [W, A, 2] f32        agent_type [W, A] i64      predicted [W, A] bool
    future_state  [W, A, T_f, 4] f32   future_valid [W, A, T_f] bool
    signal_state  [W, S, T_h] i64
    num_agents    [W] i64       real agents per window (the rest of A is padding)
    dt            [] f64        step length (s)
    agent_signal  [W, A] i64    optional (SUMO recordings): each agent's own stop line, a row of
                                signal_xy (`SceneTensors.agent_signal`; padding OWN_SIGNAL_UNKNOWN)
    agent_route   [W, A, R, 2] f32  agent_route_valid [W, A, R] bool   optional, together (SUMO
                                recordings): each agent's route ahead (`SceneTensors.agent_route`)

`manifest.json` beside the shards: {"format": SHARD_FORMAT, "source", "licence", "shards": [{"file",
"windows", "agents", "lanes", "signals"}], "counts": {...}, "stats": {...}, ...}.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import torch

from model.scene import LANE_ATTR_DIM, NUM_ROUTE_POINTS, OWN_SIGNAL_UNKNOWN, FutureTensors, SceneTensors

SHARD_FORMAT = 1

_WINDOW_KEYS = ("agent_state", "agent_valid", "agent_size", "agent_type", "predicted", "future_state",
                "future_valid", "signal_state")  # fmt: skip
_MAP_KEYS = ("origin", "lane_xy", "lane_valid", "lane_attr", "signal_xy", "signal_valid")
_DTYPES = {
    "origin": np.float64, "lane_xy": np.float32, "lane_valid": np.bool_, "lane_attr": np.float32,
    "signal_xy": np.float32, "signal_valid": np.bool_, "agent_state": np.float32,
    "agent_valid": np.bool_, "agent_size": np.float32, "agent_type": np.int64, "predicted": np.bool_,
    "future_state": np.float32, "future_valid": np.bool_, "signal_state": np.int64, "num_agents": np.int64,
    "agent_signal": np.int64, "agent_route": np.float32, "agent_route_valid": np.bool_,
}  # fmt: skip


class ShardError(ValueError):
    """A shard or manifest that is missing, unreadable or disagrees with itself."""


@dataclasses.dataclass(frozen=True)
class Shard:
    """The arrays of one shard (see the module docstring for shapes)."""

    arrays: dict[str, np.ndarray]
    dt: float

    @property
    def num_windows(self) -> int:
        return int(self.arrays["agent_state"].shape[0])

    def window(self, w: int) -> tuple[SceneTensors, FutureTensors]:
        """Window `w` as (scene, future), trimmed to its real agents."""
        a = self.arrays
        n = int(a["num_agents"][w])
        t = lambda x: torch.from_numpy(np.ascontiguousarray(x))  # noqa: E731
        scene = SceneTensors(
            agent_state=t(a["agent_state"][w, :n]), agent_valid=t(a["agent_valid"][w, :n]),
            agent_size=t(a["agent_size"][w, :n]), agent_type=t(a["agent_type"][w, :n]),
            predicted=t(a["predicted"][w, :n]), lane_xy=t(a["lane_xy"]), lane_valid=t(a["lane_valid"]),
            lane_attr=t(a["lane_attr"]), signal_xy=t(a["signal_xy"]), signal_state=t(a["signal_state"][w]),
            signal_valid=t(a["signal_valid"]), origin=t(a["origin"]), dt=self.dt,
            agent_signal=t(a["agent_signal"][w, :n]) if "agent_signal" in a else None,
            agent_route=t(a["agent_route"][w, :n]) if "agent_route" in a else None,
            agent_route_valid=t(a["agent_route_valid"][w, :n]) if "agent_route" in a else None,
        )  # fmt: skip
        return scene, FutureTensors(t(a["future_state"][w, :n]), t(a["future_valid"][w, :n]))


def write_shard(path: str | Path, dt: float, **arrays: np.ndarray) -> dict:
    """Check and write one shard atomically; returns its manifest entry."""
    missing = set(_MAP_KEYS + _WINDOW_KEYS + ("num_agents",)) - set(arrays)
    if missing:
        raise ShardError(f"{path}: missing arrays {sorted(missing)}")
    out = {k: np.ascontiguousarray(np.asarray(v, dtype=_DTYPES[k])) for k, v in arrays.items()}
    _check(str(path), out)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    with os.fdopen(fd, "wb") as f:
        _savez_fixed(f, {"dt": np.float64(dt), **out})
    os.chmod(tmp, 0o644)  # mkstemp creates 0600; shards are shared data
    os.replace(tmp, path)
    w, a = out["agent_state"].shape[:2]
    return {"file": path.name, "windows": int(w), "agents": int(a), "lanes": int(out["lane_xy"].shape[0]),
            "signals": int(out["signal_xy"].shape[0])}  # fmt: skip


_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed member date: the same arrays give the same bytes


def _savez_fixed(f, arrays: dict[str, np.ndarray]) -> None:
    """`np.savez_compressed` with a fixed member date and sorted keys (np.savez stamps the current time,
    so re-recording the same data gave different bytes)."""
    with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        for key in sorted(arrays):
            info = zipfile.ZipInfo(key + ".npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(arrays[key]), allow_pickle=False)


def _check(name: str, a: dict[str, np.ndarray]) -> None:
    w, n_a, t_h = a["agent_state"].shape[:3]
    t_f = a["future_state"].shape[2]
    n_l, n_p = a["lane_xy"].shape[:2]
    n_s = a["signal_xy"].shape[0]
    want = {
        "origin": (2,), "lane_xy": (n_l, n_p, 2), "lane_valid": (n_l, n_p), "lane_attr": (n_l, LANE_ATTR_DIM),
        "signal_xy": (n_s, 2), "signal_valid": (n_s,), "agent_state": (w, n_a, t_h, 4),
        "agent_valid": (w, n_a, t_h), "agent_size": (w, n_a, 2), "agent_type": (w, n_a),
        "predicted": (w, n_a), "future_state": (w, n_a, t_f, 4), "future_valid": (w, n_a, t_f),
        "signal_state": (w, n_s, t_h), "num_agents": (w,),
    }  # fmt: skip
    if "agent_signal" in a:
        want["agent_signal"] = (w, n_a)
        if ((a["agent_signal"] < OWN_SIGNAL_UNKNOWN) | (a["agent_signal"] >= n_s)).any():
            raise ShardError(f"{name}: 'agent_signal' has values outside {OWN_SIGNAL_UNKNOWN}..{n_s - 1}")
    if ("agent_route" in a) != ("agent_route_valid" in a):
        raise ShardError(f"{name}: 'agent_route' and 'agent_route_valid' come together")
    if "agent_route" in a:
        want["agent_route"] = (w, n_a, NUM_ROUTE_POINTS, 2)
        want["agent_route_valid"] = (w, n_a, NUM_ROUTE_POINTS)
    for k, shape in want.items():
        if tuple(a[k].shape) != shape:
            raise ShardError(f"{name}: '{k}' has shape {list(a[k].shape)}, expected {list(shape)}")
    if (a["num_agents"] > n_a).any() or (a["num_agents"] < 0).any():
        raise ShardError(f"{name}: num_agents outside [0, {n_a}]")
    for k in ("agent_state", "future_state", "lane_xy", "signal_xy", "agent_size", "lane_attr", "agent_route"):
        if k in a and not np.isfinite(a[k]).all():
            raise ShardError(f"{name}: '{k}' has non-finite values")


def read_shard(path: str | Path, entry: dict | None = None) -> Shard:
    """Read and check one shard; `entry` (its manifest line) must agree with the arrays."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "dt"}
            dt = float(z["dt"])
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise ShardError(f"{path}: unreadable shard ({type(e).__name__}: {e})") from None
    missing = set(_MAP_KEYS + _WINDOW_KEYS + ("num_agents",)) - set(arrays)
    if missing:
        raise ShardError(f"{path}: missing arrays {sorted(missing)}")
    _check(str(path), arrays)
    if entry is not None:
        got = {"windows": arrays["agent_state"].shape[0], "agents": arrays["agent_state"].shape[1],
               "lanes": arrays["lane_xy"].shape[0], "signals": arrays["signal_xy"].shape[0]}  # fmt: skip
        for k, v in got.items():
            if k in entry and int(entry[k]) != int(v):
                raise ShardError(f"{path}: manifest says {k}={entry[k]}, the shard has {v}")
    return Shard(arrays, dt)


def write_manifest(folder: str | Path, manifest: dict) -> Path:
    folder = Path(folder)
    manifest = {"format": SHARD_FORMAT, **manifest}
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".json.tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(manifest, f, indent=2, sort_keys=True)
        f.write("\n")
    os.chmod(tmp, 0o644)
    path = folder / "manifest.json"
    os.replace(tmp, path)
    return path


def read_manifest(folder: str | Path) -> dict:
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        raise ShardError(f"{path}: no manifest (is {folder} a shard folder?)")
    try:
        m = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ShardError(f"{path}: malformed JSON ({e})") from None
    if not isinstance(m, dict) or m.get("format") != SHARD_FORMAT:
        raise ShardError(f"{path}: shard format {m.get('format') if isinstance(m, dict) else '?'}, "
                         f"expected {SHARD_FORMAT}")  # fmt: skip
    if not isinstance(m.get("shards"), list):
        raise ShardError(f"{path}: no 'shards' list")
    return m
