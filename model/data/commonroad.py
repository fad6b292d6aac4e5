"""CommonRoad XML scenarios (NGSIM and others) -> shards, through `commonroad-io` (optional extra
`import`: `pip install tsdit-sumo[import]`).

* Lanelets become lane centre lines (`center_vertices`, driving order) with their successors
  (`lane_next`, in the shard's meta sidecar), speed limit from MAX_SPEED traffic signs where given
  (0 = unknown), width from the left/right bounds, internal = lanelet type `intersection`, allowed
  classes from `user_one_way`/`user_bidirectional` or the lanelet type.
* Dynamic obstacles: initial state + trajectory states (position, orientation, velocity, time_step),
  types (car/taxi/priority vehicle -> PASSENGER unless longer than 7 m, truck/bus -> TRUCK_BUS,
  motorcycle, bicycle, pedestrian), rectangle length/width (circles: the diameter; polygons: extent).
* Traffic lights: one signal per lanelet that references a light, stop point = the lanelet's stop
  line centre (else its end), state per step from the light's cycle.

Scenes shorter than 1 + 10 + 80 steps still give windows: the future is valid only as far as the
scene goes (useful for open-loop evaluation). `stride` cuts more windows out of long scenes.
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import numpy as np

from model.data.lanes import (
    COMMONROAD_LICENCE,
    DEFAULT_LANE_WIDTH_M,
    TRUCK_BUS_LENGTH_M,
    DataImportError,
    RawScene,
    default_currents,
    lane_attr_rows,
    vehicle_lane_allows,
    write_scenes,
)
from model.scene import NUM_AGENT_TYPES, AgentType, SignalState

log = logging.getLogger(__name__)

_CAR = ("car", "taxi", "priorityVehicle", "unknown")
_TYPES = {"truck": AgentType.TRUCK_BUS, "bus": AgentType.TRUCK_BUS, "motorcycle": AgentType.MOTORCYCLE,
          "bicycle": AgentType.BICYCLE, "pedestrian": AgentType.PEDESTRIAN}  # fmt: skip
_USERS = {
    "vehicle": (AgentType.PASSENGER, AgentType.TRUCK_BUS, AgentType.MOTORCYCLE),
    "car": (AgentType.PASSENGER,), "taxi": (AgentType.PASSENGER,), "priorityVehicle": (AgentType.PASSENGER,),
    "truck": (AgentType.TRUCK_BUS,), "bus": (AgentType.TRUCK_BUS,), "motorcycle": (AgentType.MOTORCYCLE,),
    "bicycle": (AgentType.BICYCLE,), "pedestrian": (AgentType.PEDESTRIAN,),
}  # fmt: skip
_LIGHT = {"red": SignalState.RED, "redYellow": SignalState.RED, "yellow": SignalState.YELLOW,
          "green": SignalState.GREEN, "inactive": SignalState.OFF}  # fmt: skip


def _open(path: Path):
    try:
        from commonroad.common.file_reader import CommonRoadFileReader
    except ImportError:
        raise DataImportError(path, "needs commonroad-io (pip install 'tsdit-sumo[import]')") from None
    out = io.StringIO()
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(out):
            warnings.simplefilter("ignore")
            scenario, _ = CommonRoadFileReader(str(path)).open()
    except OSError as e:
        raise DataImportError(path, f"cannot read ({e.strerror or e})") from None
    except (ValueError, KeyError, AttributeError, TypeError, IndexError, AssertionError, SyntaxError) as e:
        raise DataImportError(path, f"not a CommonRoad scenario ({type(e).__name__}: {e})") from None
    if out.getvalue().strip():
        log.debug("%s: commonroad-io said: %s", path, out.getvalue().strip().replace("\n", "; ")[:500])
    return scenario


def _step(t) -> int:
    return int(getattr(t, "start", t))  # exact int or an Interval


def _position(state) -> np.ndarray | None:
    p = getattr(state, "position", None)
    if p is None:
        return None
    if hasattr(p, "center"):  # a Shape (uncertain position)
        p = p.center
    p = np.asarray(p, np.float64).reshape(-1)
    return p[:2] if p.size >= 2 and np.isfinite(p[:2]).all() else None


def _value(state, name: str) -> float | None:
    v = getattr(state, name, None)
    if v is None:
        return None
    v = float(getattr(v, "start", v)) if not hasattr(v, "center") else float(v.center)
    return v if np.isfinite(v) else None


def _shape_size(shape) -> tuple[float, float]:
    if hasattr(shape, "length") and hasattr(shape, "width"):
        return float(shape.length), float(shape.width)
    if hasattr(shape, "radius"):
        return 2.0 * float(shape.radius), 2.0 * float(shape.radius)
    verts = getattr(shape, "vertices", None)
    if verts is not None and len(verts):
        ext = np.ptp(np.asarray(verts, np.float64), axis=0)
        return float(ext.max()), float(ext.min())
    return 0.0, 0.0


def _agent_type(obstacle, length: float) -> int | None:
    kind = getattr(obstacle.obstacle_type, "value", str(obstacle.obstacle_type))
    if kind in _CAR:
        return int(AgentType.TRUCK_BUS if length > TRUCK_BUS_LENGTH_M else AgentType.PASSENGER)
    t = _TYPES.get(kind)
    return None if t is None else int(t)


def _lanelet_allows(lanelet) -> np.ndarray:
    users = {
        getattr(u, "value", str(u))
        for u in (lanelet.user_one_way or set()) | (lanelet.user_bidirectional or set())
    }
    types = {getattr(t, "value", str(t)) for t in (lanelet.lanelet_type or set())}
    if not users:
        if types & {"sidewalk", "crosswalk"}:
            users = {"pedestrian"}
        elif "bicycleLane" in types:
            users = {"bicycle"}
        elif types & {"busLane", "busStop"}:
            users = {"bus"}
    if not users:
        return vehicle_lane_allows()
    a = np.zeros(NUM_AGENT_TYPES, bool)
    for u in users:
        for t in _USERS.get(u, ()):
            a[t] = True
    return a


def _speed_limits(network) -> dict[int, float]:
    """{traffic sign id: max speed (m/s)} of the MAX_SPEED signs."""
    out = {}
    for sign in network.traffic_signs:
        for el in sign.traffic_sign_elements:
            if getattr(el.traffic_sign_element_id, "name", "") == "MAX_SPEED" and el.additional_values:
                try:
                    out[sign.traffic_sign_id] = float(el.additional_values[0])
                except ValueError:
                    pass
    return out


def read_commonroad(path: str | Path, stride: int | None = None) -> tuple[RawScene, dict]:
    """Parse one CommonRoad XML scenario; returns the RawScene and per-file counts."""
    path = Path(path)
    sc = _open(path)
    dt = float(sc.dt)
    net = sc.lanelet_network

    tracks, ids, types, sizes, dropped = [], [], [], [], 0
    for ob in sc.dynamic_obstacles:
        length, width = _shape_size(ob.obstacle_shape)
        t = _agent_type(ob, length)
        if t is None:
            dropped += 1
            continue
        states = [ob.initial_state]
        traj = getattr(getattr(ob, "prediction", None), "trajectory", None)
        if traj is not None:
            states += list(traj.state_list)
        rows = []
        for s in states:
            p = _position(s)
            if p is None or getattr(s, "time_step", None) is None:
                continue
            vx, vy = _value(s, "velocity"), _value(s, "velocity_y")
            speed = None if vx is None else float(np.hypot(vx, vy or 0.0))
            rows.append((_step(s.time_step), p[0], p[1], _value(s, "orientation"), speed))
        if not rows:
            dropped += 1
            continue
        tracks.append(rows)
        ids.append(ob.obstacle_id)
        types.append(t)
        sizes.append((length, width))
    if not tracks:
        raise DataImportError(path, "no dynamic obstacles with trajectories")
    t0 = min(r[0] for rows in tracks for r in rows)
    t_n = max(r[0] for rows in tracks for r in rows) - t0 + 1
    a_n = len(tracks)
    xy = np.zeros((a_n, t_n, 2))
    yaw = np.full((a_n, t_n), np.nan)
    speed = np.full((a_n, t_n), np.nan)
    valid = np.zeros((a_n, t_n), bool)
    for a, rows in enumerate(tracks):
        for step, x, y, o, v in rows:
            k = step - t0
            xy[a, k] = (x, y)
            yaw[a, k] = np.nan if o is None else o
            speed[a, k] = np.nan if v is None else v
            valid[a, k] = True
    # missing orientation / velocity: from the motion (finite differences)
    d = np.gradient(xy, dt, axis=1) if t_n > 1 else np.zeros_like(xy)
    yaw = np.where(np.isnan(yaw), np.arctan2(d[..., 1], d[..., 0]), yaw)
    speed = np.where(np.isnan(speed), np.hypot(d[..., 0], d[..., 1]), speed)

    lanelets = list(net.lanelets)
    limits = _speed_limits(net)
    polys, lane_ids, speeds, widths, internal, allows, lane_next = [], [], [], [], [], [], {}
    for ll in lanelets:
        polys.append(np.asarray(ll.center_vertices, np.float64))
        lane_ids.append(ll.lanelet_id)
        lane_next[ll.lanelet_id] = list(ll.successor or [])
        sp = [limits[s] for s in (ll.traffic_signs or ()) if s in limits]
        speeds.append(min(sp) if sp else 0.0)
        left, right = np.asarray(ll.left_vertices), np.asarray(ll.right_vertices)
        widths.append(float(np.linalg.norm(left - right, axis=1).mean()) if left.shape == right.shape
                      else DEFAULT_LANE_WIDTH_M)  # fmt: skip
        internal.append("intersection" in {getattr(t, "value", str(t)) for t in (ll.lanelet_type or set())})
        allows.append(_lanelet_allows(ll))
    attr = lane_attr_rows(len(polys), np.asarray(speeds), np.asarray(widths), np.asarray(internal, bool),
                          np.asarray(allows, bool).reshape(-1, NUM_AGENT_TYPES))  # fmt: skip

    sig_xy, sig_rows, sig_lane = [], [], []
    lights = {tl.traffic_light_id: tl for tl in net.traffic_lights}
    for ll in lanelets:
        for tl_id in sorted(ll.traffic_lights or ()):
            tl = lights.get(tl_id)
            if tl is None:
                continue
            stop = ll.stop_line
            if stop is not None and stop.start is not None and stop.end is not None:
                p = (np.asarray(stop.start, np.float64) + np.asarray(stop.end, np.float64)) / 2
            else:
                p = np.asarray(ll.center_vertices[-1], np.float64)
            row = np.zeros(t_n, np.int64)
            if getattr(tl, "active", True):
                for k in range(t_n):
                    st = tl.get_state_at_time_step(t0 + k)
                    row[k] = int(_LIGHT.get(getattr(st, "value", str(st)), SignalState.OFF))
            sig_xy.append(p[:2])
            sig_rows.append(row)
            sig_lane.append(ll.lanelet_id)

    currents = default_currents(t_n, stride)
    raw = RawScene(
        scene_id=str(sc.scenario_id), source=str(path), dt=dt, xy=xy, yaw=np.where(valid, yaw, 0.0),
        speed=np.where(valid, speed, 0.0), valid=valid, size=np.asarray(sizes, np.float64),
        agent_type=np.asarray(types, np.int64), agent_ids=ids, lanes=polys, lane_ids=lane_ids, lane_attr=attr,
        lane_next=lane_next, signal_xy=np.asarray(sig_xy, np.float64).reshape(-1, 2),
        signal_state=np.asarray(sig_rows, np.int64).reshape(-1, t_n), signal_lane=sig_lane, currents=currents,
        extra={"first_time_step": t0,
               "lane_prev": {str(ll.lanelet_id): list(ll.predecessor or []) for ll in lanelets},
               "lane_left": {str(ll.lanelet_id): [ll.adj_left, bool(ll.adj_left_same_direction)]
                             for ll in lanelets if ll.adj_left is not None},
               "lane_right": {str(ll.lanelet_id): [ll.adj_right, bool(ll.adj_right_same_direction)]
                              for ll in lanelets if ll.adj_right is not None}},
    )  # fmt: skip
    counts = {"obstacles": len(sc.dynamic_obstacles), "dropped_obstacles": dropped, "lanelets": len(lanelets),
              "steps": t_n}  # fmt: skip
    return raw, counts


def import_commonroad(paths: list[Path], out_dir: Path, stride: int | None = None) -> dict:
    """Convert CommonRoad XML scenarios into shards (one per file) + manifest."""
    paths = [Path(p) for p in paths]
    extra = {"dropped_obstacles": 0, "scenes_dt_not_0.1": 0}

    def scenes():
        for p in paths:
            if not p.is_file():
                raise DataImportError(p, "no such file")
            raw, c = read_commonroad(p, stride)
            extra["dropped_obstacles"] += c["dropped_obstacles"]
            if abs(raw.dt - 0.1) > 1e-6:
                extra["scenes_dt_not_0.1"] += 1
                log.warning("%s: step %.3f s, not the model's 0.1 s (the shard keeps its dt)", p, raw.dt)
            yield raw

    return write_scenes(scenes(), out_dir, "commonroad", COMMONROAD_LICENCE, paths, counts=extra)
