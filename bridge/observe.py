"""Per-step reading of SUMO into numpy, the history ring buffer, and SceneTensors construction.

Reading uses libsumo getters (DESIGN.md section 8: a few microseconds per vehicle, faster than
subscriptions under libsumo). Static properties (size, class, type limits) are read once, when a
vehicle is first seen. Tensorize is one vectorised pass: no Python loop over vehicles.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from collections.abc import Sequence

import numba
import numpy as np
import torch

from bridge.convert import (
    front_to_centre,
    signal_chars_to_state,
    sumo_angle_to_yaw,
    to_scene,
    unit_heading,
    vclass_to_agent_type,
)
from bridge.network import MapTensors
from bridge.session import BoundCalls, VehicleCalls
from model.scene import OWN_SIGNAL_NONE, SceneTensors


@dataclasses.dataclass(frozen=True)
class Frame:
    """Every vehicle in the simulation at one step (network coordinates, model conventions).

    Attributes:
        time_s: simulation time (s).
        ids: [A] vehicle ids, SUMO's order.
        slot: [A] i64, each vehicle's row in the History.
        xy: [A, 2] f64, m, box centre, network coordinates.
        yaw: [A] f64, rad, counter-clockwise from +x.
        heading: [A, 2] f64, the unit vectors of `yaw` (None when made: computed from `yaw`).
        speed: [A] f64, m/s.
        signal_state: [S] i64, SignalState of each controlled link.
        signal_chars: SUMO's state strings of every traffic light, concatenated (SignalLayout order).
        id_set: the ids as a set (None when made: built from `ids`; the Observer passes the one it
            read them into).
    """

    time_s: float
    ids: tuple[str, ...]
    slot: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    signal_state: np.ndarray
    signal_chars: str = ""
    id_set: frozenset[str] | None = dataclasses.field(default=None, repr=False, compare=False)
    heading: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)

    def __post_init__(self):
        if self.id_set is None:
            object.__setattr__(self, "id_set", frozenset(self.ids))
        if self.heading is None:
            object.__setattr__(self, "heading", unit_heading(self.yaw))

    @property
    def num_vehicles(self) -> int:
        return len(self.ids)

    @functools.cached_property
    def row_of(self) -> dict[str, int]:
        """Each vehicle id's row in this frame (built once, on first use)."""
        return dict(zip(self.ids, range(len(self.ids))))

    def rows_of(self, ids: Sequence[str]) -> np.ndarray:
        """Rows [k] i64 of the vehicles `ids` [k] in this frame (-1: not in it)."""
        return np.fromiter(map(self.row_of.get, ids, itertools.repeat(-1)), np.int64, len(ids))

    def speed_of(self, ids: Sequence[str]) -> np.ndarray:
        """Speeds [k] (m/s) of the vehicles `ids` [k] in this frame (0 where not in it)."""
        rows = self.rows_of(ids)
        return np.where(rows >= 0, self.speed[rows], 0.0) if len(self.speed) else np.zeros(len(rows))


@dataclasses.dataclass(frozen=True)
class SignalLayout:
    """Where the signal-controlled links are (read once after SUMO starts).

    Attributes:
        tls_ids: traffic light ids, in the order their state strings are concatenated.
        char_index: [S] i64, index of each link's character in the concatenated state string.
        stop_xy: [S, 2] f64, stop line centre (end of the incoming lane), network coordinates.
        stop_dir: [S, 2] f64, unit driving direction at the stop line.
        stop_width: [S] f64, width of the incoming lane (m).
        in_lane: [S] incoming lane id of each link.
        link_char: (incoming lane, outgoing edge) -> index of that link's character in the state
            string (the first such link).
        signalled_lanes: the lanes with a signal-controlled link at their end.
        link_row: (incoming lane, outgoing edge) -> the row (of `stop_xy`, the scene's signals) of
            that link's stop line (the first such link).
    """

    tls_ids: tuple[str, ...]
    char_index: np.ndarray
    stop_xy: np.ndarray
    stop_dir: np.ndarray
    stop_width: np.ndarray
    in_lane: tuple[str, ...]
    link_char: dict[tuple[str, str], int] = dataclasses.field(default_factory=dict)
    signalled_lanes: frozenset[str] = frozenset()
    link_row: dict[tuple[str, str], int] = dataclasses.field(default_factory=dict)

    @property
    def num_signals(self) -> int:
        return len(self.char_index)

    @staticmethod
    def read(api, map_: MapTensors) -> SignalLayout:
        lane_index = {lid: i for i, lid in enumerate(map_.lane_ids)}
        tls_ids, char_index, xy, direction, width, in_lanes = [], [], [], [], [], []
        link_char: dict[tuple[str, str], int] = {}
        link_row: dict[tuple[str, str], int] = {}
        offset = 0
        for tls in api.trafficlight.getIDList():
            links = api.trafficlight.getControlledLinks(tls)
            n = len(api.trafficlight.getRedYellowGreenState(tls))
            seen = set()
            for k, group in enumerate(links):
                for in_lane, out_lane, _via in group:
                    link_char.setdefault((in_lane, out_lane.rpartition("_")[0]), offset + k)
                    if (in_lane, out_lane) in seen or in_lane not in lane_index:
                        continue
                    seen.add((in_lane, out_lane))
                    link_row.setdefault((in_lane, out_lane.rpartition("_")[0]), len(char_index))
                    shape = map_.lane_shapes[lane_index[in_lane]]
                    d = shape[-1] - shape[-2]
                    char_index.append(offset + k)
                    xy.append(shape[-1])
                    direction.append(d / max(float(np.linalg.norm(d)), 1e-9))
                    width.append(float(map_.lane_width[lane_index[in_lane]]))
                    in_lanes.append(in_lane)
            tls_ids.append(tls)
            offset += n
        return SignalLayout(
            tls_ids=tuple(tls_ids),
            char_index=np.asarray(char_index, dtype=np.int64),
            stop_xy=np.asarray(xy, dtype=np.float64).reshape(-1, 2),
            stop_dir=np.asarray(direction, dtype=np.float64).reshape(-1, 2),
            stop_width=np.asarray(width, dtype=np.float64),
            in_lane=tuple(in_lanes),
            link_char=link_char,
            signalled_lanes=frozenset(lane for lane, _ in link_char),
            link_row=link_row,
        )

    def own_rows(self, lanes: Sequence[str], next_edges: Sequence[str]) -> np.ndarray:
        """`SceneTensors.agent_signal` [n] of vehicles on `lanes` [n] whose routes go on to `next_edges`
        [n] ("": the route ends here): the row of the stop line of the link between them, or
        OWN_SIGNAL_NONE (no signal at that lane's end towards that edge, or a lane inside a junction)."""
        return np.fromiter(map(self.link_row.get, zip(lanes, next_edges), itertools.repeat(OWN_SIGNAL_NONE)),
                           np.int64, len(lanes))  # fmt: skip

    def state(self, trafficlight) -> tuple[np.ndarray, str]:
        """Current SignalState [S] of every link and the concatenated state strings: one getter per
        traffic light, one lookup. `trafficlight`: SUMO's traffic light domain (or `BoundCalls` of it)."""
        if not self.tls_ids:
            return np.zeros(0, dtype=np.int64), ""
        chars = "".join(map(trafficlight.getRedYellowGreenState, self.tls_ids))
        return signal_chars_to_state(chars)[self.char_index], chars


def read_own_signals(api, layout: SignalLayout, ids: Sequence[str]) -> np.ndarray:
    """`SceneTensors.agent_signal` [n] of the vehicles `ids`, asked of SUMO (their lane, route and
    route index: three calls each, for the recorder's windows; the loop finds the same from its survey)."""
    v = api.vehicle
    lanes, next_edges = [], []
    for vid in ids:
        route, ri = v.getRoute(vid), v.getRouteIndex(vid)
        lanes.append(v.getLaneID(vid))  # (a lane inside a junction is no link's incoming lane)
        next_edges.append(route[ri + 1] if 0 <= ri < len(route) - 1 else "")
    return layout.own_rows(lanes, next_edges)


class VehicleTable:
    """Per-vehicle rows: static properties and the history ring buffer, reused as vehicles come and go.

    Attributes (rows are slots; C is the capacity, grown by doubling):
        length, width: [C] f64, m.   size: [C, 2] f32, (length, width) m.   agent_type: [C] i64.
        vclass, vtype: [C] object (str).
        max_speed, accel, decel, emergency_decel, min_gap, tau: [C] f64, the vehicle type's limits.
        sigma: [C] f64, the type's driver imperfection (Krauss dawdling, 0-1).
        speed_factor: [C] f64, the vehicle's factor on speed limits (SUMO's `speedFactor`, drawn per vehicle).
        hist: [C, 2 T_h, 4] f32, (x, y, yaw, speed), scene frame, ring over the time axis with every
            step in two columns (c and c + T_h): the last T_h steps are always one contiguous window.
        hist_valid: [C, 2 T_h] bool, the same layout.
        admitted: [C] i64, the admission number of each row's vehicle (1, 2, ... in the order admitted):
            tells a row's vehicle from the one that had the row before.
    """

    def __init__(self, t_history: int, origin: np.ndarray, capacity: int = 256):
        self.t_history = t_history
        self.origin = origin
        self.slot_of: dict[str, int] = {}
        self._free: list[int] = []
        self.head = -1  # ring column of the current step
        self._admissions = 0
        self._alloc(capacity)

    def _alloc(self, capacity: int) -> None:
        def grow(a: np.ndarray | None, shape, dtype, fill):
            new = np.full(shape, fill, dtype=dtype)
            if a is not None:
                new[: len(a)] = a
            return new

        old = getattr(self, "length", None)
        n_old = 0 if old is None else len(old)
        get = lambda name: getattr(self, name, None)  # noqa: E731
        c, t = capacity, self.t_history
        self.length = grow(get("length"), c, np.float64, 0.0)
        self.width = grow(get("width"), c, np.float64, 0.0)
        self.size = grow(get("size"), (c, 2), np.float32, 0.0)
        self.agent_type = grow(get("agent_type"), c, np.int64, 0)
        self.vclass = grow(get("vclass"), c, object, "")
        self.vtype = grow(get("vtype"), c, object, "")
        for name in ("max_speed", "accel", "decel", "emergency_decel", "min_gap", "tau", "sigma", "speed_factor"):
            setattr(self, name, grow(get(name), c, np.float64, 0.0))
        self.hist = grow(get("hist"), (c, 2 * t, 4), np.float32, 0.0)
        self.hist_valid = grow(get("hist_valid"), (c, 2 * t), bool, False)
        self.admitted = grow(get("admitted"), c, np.int64, 0)
        self._free.extend(range(capacity - 1, n_old - 1, -1))

    @property
    def capacity(self) -> int:
        return len(self.length)

    def admit(self, api, vid: str) -> int:
        """Give a newly seen vehicle a slot and read its static properties (once)."""
        if not self._free:
            self._alloc(2 * self.capacity)
        s = self._free.pop()
        v = api.vehicle
        self.slot_of[vid] = s
        self._admissions += 1
        self.admitted[s] = self._admissions
        self.length[s] = v.getLength(vid)
        self.width[s] = v.getWidth(vid)
        self.size[s] = self.length[s], self.width[s]
        self.vclass[s] = v.getVehicleClass(vid)
        self.vtype[s] = v.getTypeID(vid)
        self.agent_type[s] = vclass_to_agent_type(self.vclass[s])
        self.max_speed[s] = v.getMaxSpeed(vid)
        self.accel[s] = v.getAccel(vid)
        self.decel[s] = v.getDecel(vid)
        self.emergency_decel[s] = v.getEmergencyDecel(vid)
        self.min_gap[s] = v.getMinGap(vid)
        self.tau[s] = v.getTau(vid)
        self.sigma[s] = v.getImperfection(vid)
        self.speed_factor[s] = v.getSpeedFactor(vid)
        self.hist_valid[s] = False
        return s

    def release(self, vid: str) -> None:
        s = self.slot_of.pop(vid)
        self.hist_valid[s] = False
        self._free.append(s)

    def push(self, slot: np.ndarray, xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray) -> None:
        """Write the current step for the vehicles in `slot` [A]; everyone else is missing at this step."""
        self.head = (self.head + 1) % self.t_history
        _push(self.hist, self.hist_valid, self.head, self.t_history, slot, to_scene(xy, self.origin), yaw, speed)

    def among(self, frame_slot: np.ndarray, vids) -> np.ndarray:
        """[A] bool: which of the frame's vehicles (in rows `frame_slot` [A] of this table) are among `vids`
        (ids; those not in the table are ignored). Looked up by row, one step per id in `vids`: no pass
        over the frame's ids (a few vehicles among hundreds)."""
        slot_of = self.slot_of
        mark = np.zeros(self.capacity, dtype=bool)
        mark[[slot_of[v] for v in vids if v in slot_of]] = True
        return mark[frame_slot]

    def rows_now(self, frame_slot: np.ndarray, slots: np.ndarray, admitted: np.ndarray) -> np.ndarray:
        """Each vehicle's row [n] in the current frame (whose vehicles sit in rows `frame_slot` [A] of this
        table), for the vehicles that sat in rows `slots` [n] with admission numbers `admitted` [n] (-1:
        gone since). No id lookup."""
        row_of = np.full(self.capacity, -1, dtype=np.int64)
        row_of[frame_slot] = np.arange(len(frame_slot))
        return np.where(self.admitted[slots] == admitted, row_of[slots], -1)

    def previous_speed(self, slot: np.ndarray) -> np.ndarray:
        """Speed [A] f32 (m/s) of `slot` [A] at the step before the current one (NaN where not seen then)."""
        col = (self.head - 1) % self.t_history
        return np.where(self.hist_valid[slot, col], self.hist[slot, col, 3], np.float32(np.nan))

    def history(self, slot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Chronological history of `slot` [A]: state [A, T_h, 4] f32 and valid [A, T_h] (last = now)."""
        k = (self.head + 1) % self.t_history  # the column of the oldest step: the window k .. k + T_h - 1
        window = slice(k, k + self.t_history)
        return self.hist[slot, window], self.hist_valid[slot, window]


@numba.njit(cache=True, error_model="numpy")
def _push(hist: np.ndarray, hist_valid: np.ndarray, h: int, t_history: int, slot: np.ndarray, xy: np.ndarray,
          yaw: np.ndarray, speed: np.ndarray) -> None:  # fmt: skip
    """`VehicleTable.push` of the scene-frame positions `xy` [A, 2] f32 into ring column `h` (and its second copy,
    h + T_h) of `hist` and `hist_valid`, in one loop (measured in the loop at 500 vehicles: the eight numpy calls
    it replaced took about 0.1 ms a step)."""
    for c in range(hist.shape[0]):
        hist_valid[c, h] = False
    for k in range(len(slot)):
        s = slot[k]
        hist[s, h, 0], hist[s, h, 1] = xy[k, 0], xy[k, 1]
        hist[s, h, 2], hist[s, h, 3] = yaw[k], speed[k]
        hist_valid[s, h] = True
    for c in range(hist.shape[0]):  # (the step's second copy)
        hist[c, h + t_history] = hist[c, h]
        hist_valid[c, h + t_history] = hist_valid[c, h]


class Observer:
    """Reads one Frame per step and keeps the vehicle table and signal history current."""

    def __init__(self, api, map_: MapTensors, t_history: int, dt: float):
        self.api = api
        self.vehicle = VehicleCalls(api)  # the per-vehicle getters of `read`
        self.trafficlight = BoundCalls(api, "trafficlight", ("getRedYellowGreenState",))  # one call a light
        self.map = map_
        self.dt = dt
        self.table = VehicleTable(t_history, map_.origin)
        self.signals = SignalLayout.read(api, map_)
        self._signal_ring = np.zeros((self.signals.num_signals, t_history), dtype=np.int64)  # [S, T_h] ring
        self._signal_head = -1  # ring column of the current step
        self._map_torch = {
            "lane_xy": torch.from_numpy(np.ascontiguousarray(map_.lane_xy)),
            "lane_valid": torch.from_numpy(np.ascontiguousarray(map_.lane_valid)),
            "lane_attr": torch.from_numpy(np.ascontiguousarray(map_.lane_attr)),
            "signal_xy": torch.from_numpy(to_scene(self.signals.stop_xy, map_.origin)),
            "signal_valid": torch.ones(self.signals.num_signals, dtype=torch.bool),
            "origin": torch.from_numpy(map_.origin.astype(np.float64)),
        }

    def read(self) -> Frame:
        """All vehicles' pose and speed, and the signal states, at the current simulation time."""
        api, table = self.api, self.table
        v = self.vehicle
        ids = tuple(v.getIDList())
        known = table.slot_of
        current = frozenset(ids)
        if not known.keys() <= current:  # (set operations: most steps nobody comes or goes)
            for gone in [k for k in known if k not in current]:
                table.release(gone)
        if len(known) < len(current):
            for vid in [i for i in ids if i not in known]:  # first seen
                table.admit(api, vid)
        slot = np.fromiter(map(known.__getitem__, ids), dtype=np.int64, count=len(ids))  # [A]
        front = np.fromiter(itertools.chain.from_iterable(map(v.getPosition, ids)), np.float64, 2 * len(ids))
        front = front.reshape(-1, 2)  # [A, 2]
        angle = np.fromiter(map(v.getAngle, ids), dtype=np.float64, count=len(ids))  # [A] deg
        speed = np.fromiter(map(v.getSpeed, ids), dtype=np.float64, count=len(ids))  # [A]
        yaw = sumo_angle_to_yaw(angle)
        heading = unit_heading(yaw)  # [A, 2]
        xy = front_to_centre(front, yaw, table.length[slot], heading)
        table.push(slot, xy, yaw, speed)
        now = api.simulation.getTime()
        # every light, every step: a program can also change off its own schedule (a WAUT, a TraCI
        # client, sumo-gui, rail signals), which `getNextSwitch` does not announce
        state, chars = self.signals.state(self.trafficlight)
        self._signal_head = (self._signal_head + 1) % self._signal_ring.shape[1]
        self._signal_ring[:, self._signal_head] = state
        return Frame(now, ids, slot, xy, yaw, speed, state, chars, id_set=current, heading=heading)

    def signal_history(self) -> np.ndarray:
        """SignalState [S, T_h] of every link over the history, oldest first (a new array)."""
        k = (self._signal_head + 1) % self._signal_ring.shape[1]  # the ring column of the oldest step
        return np.concatenate([self._signal_ring[:, k:], self._signal_ring[:, :k]], 1)

    def scene(self, frame: Frame, predicted: np.ndarray, agent_signal: np.ndarray | None = None,
              agent_route: tuple[np.ndarray, np.ndarray] | None = None) -> SceneTensors:  # fmt: skip
        """SceneTensors for every vehicle of `frame`; `predicted` [A] bool marks the learned ones;
        `agent_signal` [A] i64 (optional) each one's own stop line (`SignalLayout.own_rows`);
        `agent_route` (optional) each one's route ahead [A, R, 2] f32 and its validity [A, R]
        (`route.RouteAhead.points`)."""
        state, valid = self.table.history(frame.slot)  # [A, T_h, 4], [A, T_h]
        t = self.table
        size = t.size[frame.slot]
        return SceneTensors(
            agent_state=torch.from_numpy(state),
            agent_valid=torch.from_numpy(valid),
            agent_size=torch.from_numpy(size),
            agent_type=torch.from_numpy(t.agent_type[frame.slot]),
            predicted=torch.from_numpy(np.asarray(predicted, dtype=bool)),
            signal_state=torch.from_numpy(self.signal_history()),
            dt=float(self.dt),
            map_key=self.map.key,
            agent_signal=None if agent_signal is None else torch.from_numpy(np.asarray(agent_signal, dtype=np.int64)),
            agent_route=None if agent_route is None else torch.from_numpy(agent_route[0]),
            agent_route_valid=None if agent_route is None else torch.from_numpy(agent_route[1]),
            **self._map_torch,
        )
