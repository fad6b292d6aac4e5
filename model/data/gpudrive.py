"""GPUDrive / Nocturne JSON scenes (Waymo Open Motion converted) -> shards.

One JSON file is one scene: `objects[]` with per-step `position{x,y,z}` (box centre), `heading`,
`velocity{x,y}`, `valid`, and per-object `width`, `length`, `type` (vehicle / pedestrian / cyclist),
`goalPosition`; `roads[]` with `geometry` (list of {x, y, z}) and `type` (only `lane` roads become
lane pieces; the others are road edges, lines, crosswalks, ...); optional `tl_states`
{lane id: {state[], x[], y[], time_index[]}}. Lanes have no successor links and no speed limits.

Headings: the newer GPUDrive files store radians, the older Nocturne exports degrees (unwrapped).
The unit is decided per file by which reading agrees with the direction of motion of the moving
agents (falling back to magnitude when nothing moves).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

from model.data.lanes import (
    WAYMO_LICENCE,
    DataImportError,
    RawScene,
    agent_size_and_type,
    default_currents,
    lane_attr_rows,
    wrap_angle,
    write_scenes,
)
from model.scene import SignalState

log = logging.getLogger(__name__)

_KINDS = {"vehicle": "vehicle", "pedestrian": "pedestrian", "cyclist": "cyclist", "bicycle": "cyclist"}
_SIGNAL = {
    "unknown": SignalState.OFF, "arrow_stop": SignalState.RED, "arrow_caution": SignalState.YELLOW,
    "arrow_go": SignalState.GREEN, "stop": SignalState.RED, "caution": SignalState.YELLOW,
    "go": SignalState.GREEN, "flashing_stop": SignalState.RED, "flashing_caution": SignalState.YELLOW,
}  # fmt: skip


def heading_in_degrees(heading: np.ndarray, vel: np.ndarray, valid: np.ndarray) -> bool:
    """True when `heading` [A, T] reads as degrees: compared with the velocity direction where
    speed > 2 m/s; with no moving agent, when some |heading| exceeds 2*pi."""
    moving = valid & (np.hypot(vel[..., 0], vel[..., 1]) > 2.0)
    if moving.sum() >= 3:
        va = np.arctan2(vel[..., 1], vel[..., 0])[moving]
        h = heading[moving]
        err_rad = np.median(np.abs(wrap_angle(h - va)))
        err_deg = np.median(np.abs(wrap_angle(np.deg2rad(h) - va)))
        return bool(err_deg < err_rad)
    return bool(valid.any() and np.abs(heading[valid]).max() > 2 * math.pi + 0.01)


def _xy(points: list, path: Path, what: str) -> np.ndarray:
    try:
        return np.array([[float(p["x"]), float(p["y"])] for p in points], np.float64).reshape(-1, 2)
    except (TypeError, KeyError, ValueError):
        raise DataImportError(path, f"{what}: points without numeric x/y") from None


def read_gpudrive(path: str | Path, stride: int | None = None) -> tuple[RawScene, dict]:
    """Parse one GPUDrive/Nocturne JSON scene; returns the RawScene and per-file counts. `stride`: one
    window every `stride` steps (default: one window per scene, see `default_currents`)."""
    path = Path(path)
    try:
        with open(path) as f:
            d = json.load(f)
    except OSError as e:
        raise DataImportError(path, f"cannot read ({e.strerror or e})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataImportError(path, f"not JSON ({e})") from None
    if (
        not isinstance(d, dict)
        or not isinstance(d.get("objects"), list)
        or not isinstance(d.get("roads"), list)
    ):
        raise DataImportError(path, "no 'objects' and 'roads' lists (not a GPUDrive/Nocturne scene)")
    objs = d["objects"]
    if not objs:
        raise DataImportError(path, "no objects")
    try:
        t_n = len(objs[0]["position"])
        keep, kinds = [], []
        for i, o in enumerate(objs):
            kind = _KINDS.get(str(o.get("type", "")).lower())
            if kind is None:
                continue
            if not (len(o["position"]) == len(o["heading"]) == len(o["velocity"]) == len(o["valid"]) == t_n):
                raise DataImportError(path, f"object {i}: per-step lists of different lengths")
            keep.append(o)
            kinds.append(kind)
        xy = np.array([[[p["x"], p["y"]] for p in o["position"]] for o in keep], np.float64).reshape(
            -1, t_n, 2
        )
        vel = np.array([[[v["x"], v["y"]] for v in o["velocity"]] for o in keep], np.float64).reshape(
            -1, t_n, 2
        )
        heading = np.array([o["heading"] for o in keep], np.float64).reshape(-1, t_n)
        valid = np.array([o["valid"] for o in keep], bool).reshape(-1, t_n)
        length = np.array([float(o["length"]) for o in keep])
        width = np.array([float(o["width"]) for o in keep])
    except (KeyError, TypeError, ValueError) as e:
        raise DataImportError(path, f"malformed object ({type(e).__name__}: {e})") from None
    if not (
        np.isfinite(xy[valid]).all() and np.isfinite(heading[valid]).all() and np.isfinite(vel[valid]).all()
    ):
        raise DataImportError(path, "non-finite positions, headings or velocities at valid steps")
    degrees = heading_in_degrees(heading, vel, valid)
    yaw = np.deg2rad(heading) if degrees else heading
    current = default_currents(t_n, stride)
    sizes, types = [], []
    for k, kind in enumerate(kinds):
        ln, wd, t = agent_size_and_type(np.full(t_n, length[k]), np.full(t_n, width[k]), valid[k], 10, kind)
        sizes.append((ln, wd))
        types.append(t)

    lanes, lane_ids = [], []
    for j, r in enumerate(d["roads"]):
        if not isinstance(r, dict) or r.get("type") != "lane":
            continue
        lanes.append(_xy(r.get("geometry") or [], path, f"road {j}"))
        lane_ids.append(r.get("id", j))

    sig_lane, sig_xy, sig_rows = [], [], []
    tl = d.get("tl_states") or {}
    if not isinstance(tl, dict):
        raise DataImportError(path, "'tl_states' is not an object")
    for lane, s in tl.items():
        try:
            steps = [int(x) for x in s["time_index"]]
            states = [_SIGNAL.get(str(x).lower(), SignalState.OFF) for x in s["state"]]
            px, py = float(s["x"][0]), float(s["y"][0])
        except (KeyError, TypeError, ValueError, IndexError):
            raise DataImportError(path, f"tl_states[{lane!r}]: malformed") from None
        row = np.zeros(t_n, np.int64)
        for t, st in zip(steps, states):
            if 0 <= t < t_n:
                row[t] = int(st)
        sig_lane.append(int(lane) if str(lane).lstrip("-").isdigit() else lane)
        sig_xy.append((px, py))
        sig_rows.append(row)

    ids = [o.get("id", i) for i, o in enumerate(keep)]
    raw = RawScene(
        scene_id=str(d.get("scenario_id") or d.get("name") or path.stem), source=str(path), dt=0.1,
        xy=np.where(valid[..., None], xy, 0.0), yaw=np.where(valid, yaw, 0.0),
        speed=np.where(valid, np.hypot(vel[..., 0], vel[..., 1]), 0.0), valid=valid,
        size=np.asarray(sizes, np.float64).reshape(-1, 2), agent_type=np.asarray(types, np.int64),
        agent_ids=ids, lanes=lanes, lane_ids=lane_ids, lane_attr=lane_attr_rows(len(lanes)), lane_next={},
        signal_xy=np.asarray(sig_xy, np.float64).reshape(-1, 2),
        signal_state=np.asarray(sig_rows, np.int64).reshape(-1, t_n), signal_lane=sig_lane,
        currents=current,
        extra={
            "heading_unit": "deg" if degrees else "rad",
            "goal_xy": [[o.get("goalPosition", {}).get("x"), o.get("goalPosition", {}).get("y")] for o in keep],
            "metadata": d.get("metadata") or {},
        },
    )  # fmt: skip
    counts = {"objects": len(objs), "dropped_objects_other_type": len(objs) - len(keep), "steps": t_n,
              "lanes": len(lanes), "heading_degrees": int(degrees)}  # fmt: skip
    return raw, counts


def import_gpudrive(paths: list[Path], out_dir: Path, stride: int | None = None) -> dict:
    """Convert GPUDrive/Nocturne JSON scenes into shards (one per file) + manifest."""
    paths = [Path(p) for p in paths]
    extra = {"dropped_objects_other_type": 0, "files_heading_degrees": 0}

    def scenes():
        for p in paths:
            if not p.is_file():
                raise DataImportError(p, "no such file")
            raw, c = read_gpudrive(p, stride)
            extra["dropped_objects_other_type"] += c["dropped_objects_other_type"]
            extra["files_heading_degrees"] += c["heading_degrees"]
            yield raw

    return write_scenes(scenes(), out_dir, "waymo-gpudrive-json", WAYMO_LICENCE, paths, counts=extra)
