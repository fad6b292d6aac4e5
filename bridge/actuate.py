"""The only place that moves vehicles in SUMO (DESIGN.md section 8 lists what SUMO really does).

- A learned vehicle is taken with `setSpeedMode(0)` and `setLaneChangeMode(0)` once; from then on SUMO
  applies no car-following, right-of-way or lane-changing model to it.
- Each step, a planned move is written in one of two ways (both counted in `summary.json`,
  `events.moves`):
  - `along`: the target lies on the vehicle's current lane within `ALONG_LAT_M` of its centre line,
    now and a second ahead (no lane change in progress), or anywhere on it without SUMO's sublane model
    (SUMO keeps the vehicle on the centre line either way), or on a junction's internal lane. The move
    is a speed command, `setSpeed(advance / dt)`:
    SUMO advances the vehicle exactly that far along its lane and route. One call instead of a map
    matching (measured on the 500-vehicle bench scenario: `moveToXY` ~12 us a call alone and ~57 us in the
    loop, where it searches the vehicle's whole route; `setSpeed` ~1 us).
    Only with SUMO's default Euler update, where a step advances by the new speed times the step.
  - `xy`: a lane change, a lateral offset (sublanes), or a ballistic-update scenario. `setSpeed(v)` and
    `moveToXY(..., keepRoute=1)` with a lane hint: the vehicle is placed at the target on its route.
- The angle passed to `moveToXY` is SUMO's "invalid" value: with a real angle, SUMO's map matching
  refused to leave an internal junction lane for the next route edge (measured: the vehicle stopped
  at the internal lane's end); without it, matching is by position along the route.
- The lane hint is the lane whose centre is nearest the target but, near the end of an edge, only
  among lanes that connect to the next edge of the route: SUMO obeys a lane hint even when it leads
  nowhere, and a vehicle on a lane without a connection stops at the lane's end.
- A vehicle under bridge control never arrives, so it is released to SUMO shortly before its route ends.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math

import numba
import numpy as np
import traci.constants as tc

from bridge.crossing import Crossings, LaneEnds
from bridge.safety import every_row, pick
from bridge.session import VehicleCalls

log = logging.getLogger(__name__)

SPEED_MODE_DEFAULT = 31  # SUMO's default speed mode (all checks on)
LANE_CHANGE_MODE_DEFAULT = 1621  # SUMO's default lane change mode
DECISION_TIME_S = 3.0  # within this many seconds of an edge's end, the lane must continue the route
DECISION_MIN_M = 25.0  # ... and within at least this many metres
ALONG_LAT_M = 0.3  # a target within this of the lane's centre line is written as a speed command (m)
AHEAD_S = 1.0  # how far ahead (s) `lateral_ahead` looks (the loop's LOOKAHEAD_STEPS)
AHEAD_MARGIN_M = 5.0  # ... and it counts only while that second ends this far before the lane's end
KEEP_MARGIN_M = 0.01  # `locate` keeps a vehicle's lane where its advance ends this far short of the lane's end


# dtypes of `Actuator.lane_columns()`: on a lane, internal, lane index, length, width, lane count, speed limit
_COLUMN_DTYPES = (bool, bool, np.int64, np.float64, np.float64, np.int64, np.float64)


@dataclasses.dataclass(frozen=True)
class LaneInfo:
    """What the actuator needs of one lane (read once per lane)."""

    edge: str  # the lane's edge (":..." for a junction's internal edge)
    index: int  # lane index on the edge
    length: float  # m
    width: float  # m
    lanes: int  # lanes of the edge
    internal: bool  # a junction's internal lane
    speed: float  # m/s, the lane's speed limit


@dataclasses.dataclass(frozen=True)
class Located:
    """Where the vehicles to be moved are (arrays [n], one row per vehicle id asked for).

    Attributes:
        present: the vehicle is still in the simulation (False: removed since the read).
        infos: the actuator's LaneInfo of every lane row (shared, only ever appended to): `lane(j)` is vehicle
            j's (None where absent or not on a lane).
        lane_row: i64, each vehicle's lane as its row of `Actuator.lane_columns()` (0: absent or off lane).
        pos: m, position on the lane (front bumper).
        lat: m, lateral offset from the lane's centre line, left positive.
        route_index: index of the current edge in the route.
        route_len: edges in the route.
        lane_index: i64, lane index on the edge (-1 off lane).
        on_lane: the vehicle is on a lane.
        internal: the lane is a junction's internal lane.
        to_end: m to the end of the current lane (0 on a junction or off lane).
        width: m, the lane's width (3.2 off lane).
        lane_count: i64, lanes of the current edge (1 off lane).
        next_lanes: i64, bit i set: lane i of the current edge continues to the route's next edge (0 on
            a junction, off lane, on the route's last edge, or for a vehicle not taken).
        speed_limit: m/s, the speed limit of the current lane where it is a normal one (inf on a junction
            or off lane).
        next_speed_limit: m/s, the speed limit of the route's next edge (inf: none, or not taken).
        row: i64, each vehicle's row of the actuator's per-vehicle state (0: absent; `Actuator.routes_at`,
            `next_edges_at`, `commanded_at` read it).
        left_row: i64, the junction lane the vehicle drove off last, as a row of `Actuator.lane_columns()`
            (0: none, or it came from a normal lane): its back is still on it while `pos` is less than its
            length. Known from where `Actuator.locate` found it before (0 where it was not located since).
    """

    present: np.ndarray
    infos: list[LaneInfo | None]
    lane_row: np.ndarray
    pos: np.ndarray
    lat: np.ndarray
    route_index: np.ndarray
    route_len: np.ndarray
    lane_index: np.ndarray
    on_lane: np.ndarray
    internal: np.ndarray
    to_end: np.ndarray
    width: np.ndarray
    lane_count: np.ndarray
    next_lanes: np.ndarray
    speed_limit: np.ndarray
    next_speed_limit: np.ndarray
    row: np.ndarray
    left_row: np.ndarray

    @staticmethod
    def of(present, infos, rows, columns, pos, lat, route_index, route_len, next_lanes, next_speed_limit,
           vehicle_row, left_row) -> Located:  # fmt: skip
        """Derive the per-lane arrays once (the write path reads them several times a step): `rows` [n]
        index `columns`, the per-lane arrays of `Actuator.lane_columns()`."""
        on_lane, internal, lane_index, length, width, count, limit = (c[rows] for c in columns)
        to_end = np.where(length > 0.0, length - pos, 0.0)
        return Located(present, infos, rows, pos, lat, route_index, route_len, lane_index, on_lane, internal,
                       to_end, width, count, next_lanes, limit, next_speed_limit, vehicle_row, left_row)  # fmt: skip

    def subset(self, idx: np.ndarray) -> Located:
        """The rows `idx` [m] (positions into these arrays; all of them in order: this one itself)."""
        if every_row(idx, len(self.present)):
            return self
        arrays = {f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self) if f.name != "infos"}
        return Located(infos=self.infos, **arrays)

    def lane(self, j: int) -> LaneInfo | None:
        """Vehicle j's LaneInfo (None where absent or not on a lane)."""
        return self.infos[self.lane_row[j]]


@dataclasses.dataclass(frozen=True)
class LanePlan:
    """The lane decision of every located vehicle (arrays [n]).

    Attributes:
        hint_edge(j) / hint_lane: the lane hint for `moveToXY` ("" / -1 on a junction: the route decides).
        normal: on a normal lane (not a junction's internal lane, not off lane).
        infos, lane_row: each vehicle's LaneInfo is `infos[lane_row[j]]` (as `Located.lane`).
        required: the current lane does not continue the route, so a change is needed.
        release: near the end of its route: hand it to SUMO for good, so it can arrive.
        along: the move can be written as a speed command (see the module docstring).
    """

    hint_lane: np.ndarray
    required: np.ndarray
    release: np.ndarray
    along: np.ndarray
    normal: np.ndarray
    infos: list[LaneInfo | None]
    lane_row: np.ndarray

    def hint_edge(self, j: int) -> str:
        """The edge of vehicle j's lane hint ("" on a junction)."""
        return self.infos[self.lane_row[j]].edge if self.normal[j] else ""


class LinkTable:
    """An integer kept per (lane row, edge id) pair (`Actuator.lane_columns()` rows, `Actuator.edge_id`): what lies
    at a lane's end towards a route's next edge. Looked up for many pairs at once, with no Python call per pair
    (sorted keys and a compiled binary search, `table_get`)."""

    def __init__(self) -> None:
        self._keys = np.zeros(0, dtype=np.int64)  # [k] lane row << 32 | edge id, sorted
        self._values = np.zeros(0, dtype=np.int64)  # [k]

    @staticmethod
    def keys(lane_rows: np.ndarray, edge_ids: np.ndarray) -> np.ndarray:
        """The table's key [n] of each pair."""
        return (_i64(lane_rows) << 32) | _i64(edge_ids)

    @staticmethod
    def once(lane_rows: np.ndarray, edge_ids: np.ndarray) -> np.ndarray:
        """The positions [u] of each pair's first place among these [n], in order (to `add` each pair once)."""
        return np.sort(np.unique(LinkTable.keys(lane_rows, edge_ids), return_index=True)[1])

    def get(self, lane_rows: np.ndarray, edge_ids: np.ndarray, default: int) -> np.ndarray:
        """The value [n] of each pair (`default` where it has none)."""
        return _table_get(self._keys, self._values, _i64(lane_rows), _i64(edge_ids), default)

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The sorted keys [k] and their values [k] (for compiled loops that look pairs up: `table_get`)."""
        return self._keys, self._values

    def add(self, lane_rows: np.ndarray, edge_ids: np.ndarray, values: np.ndarray) -> None:
        """Keep the values [n] of pairs the table has none for (each pair once)."""
        keys = np.concatenate([self._keys, self.keys(lane_rows, edge_ids)])
        order = np.argsort(keys, kind="stable")
        self._keys, self._values = keys[order], np.concatenate([self._values, np.asarray(values, np.int64)])[order]


class Actuator:
    """Takes, moves and releases vehicles; caches the lane topology it needs as it goes."""

    def __init__(self, api, euler: bool = True, lateral: bool = True):
        """`euler`: SUMO uses its default Euler position update (False: ballistic; every move is `xy`).
        `lateral`: vehicles can stand off their lane's centre line (SUMO's sublane model or continuous
        lane changes); without, SUMO keeps every vehicle on it and the offset is not read (0)."""
        self.api = api
        self.vehicle = VehicleCalls(api)  # the per-vehicle calls of locate, the leader search, advance_all
        self.euler = euler
        self.lateral = lateral
        self.invalid_angle = float(tc.INVALID_DOUBLE_VALUE)
        self.crossings = Crossings(api.lane)  # SUMO's junction topology, read once per lane (the loop's too)
        self._lane_row: dict[str, int] = {"": 0}  # lane id -> row of lane_columns() (0: not on a lane)
        self._row_info: list[LaneInfo | None] = [None]
        self._columns: tuple[np.ndarray, ...] = tuple(np.zeros(0, d) for d in _COLUMN_DTYPES)
        self._lanes_to: dict[tuple[str, str], tuple[int, ...]] = {}
        self._edge_from: dict[str, str] = {}  # edge -> the junction it leaves
        self._edge_ids: dict[str, int] = {}  # edge -> id (1, 2, ...)
        self._edge_names: list[str] = [""]  # edge id -> edge ("": 0, none)
        self._edge_len = np.full(1, np.nan)  # [edge ids] `edge_length` of each (NaN: not read yet)
        self._row_edge = np.zeros(0, dtype=np.int64)  # [rows] each lane row's edge id (0: not on a lane)
        self._row_lane: list[str] = [""]  # row of lane_columns() -> lane id
        # Per vehicle taken or located, one row of the arrays below (row 0: no vehicle, holding the defaults
        # that others read); one lookup a step finds every vehicle's row. Rows of vehicles forgotten
        # (handed back or gone) are reused.
        self._row_of: dict[str, int] = {}  # vehicle -> its row
        self._spare: list[int] = []
        self._routes: list[tuple[str, ...]] = [()]  # [R] each one's route, read when it was taken
        # the speed each was last commanded (NaN: none): SUMO keeps a `setSpeed` until the next, so a command
        # equal to the last is not sent again (standing vehicles: most of a jammed grid)
        self._commanded = np.full(1, np.nan)  # [R] m/s
        # each one's route index and the edge it was read on: SUMO's index moves only when the vehicle's
        # edge changes, so it is asked again only then
        self._route_len = np.zeros(1, dtype=np.int64)  # [R] edges in its route
        self._index_edge = np.full(1, -1, dtype=np.int64)  # [R] edge id at its last route index read (-1: none)
        self._index = np.full(1, -1, dtype=np.int64)  # [R] that route index
        self._next_lanes = np.zeros(1, dtype=np.int64)  # [R] `Located.next_lanes` at that index
        self._next_edge_id = np.zeros(1, dtype=np.int64)  # [R] the route's edge after that index, as an id (0: none)
        self._next_limit = np.full(1, math.inf)  # [R] that edge's speed limit (m/s; inf: none)
        # the lane row each was on when last located, and the junction lane it drove off last (`Located.left_row`)
        self._lane_at = np.zeros(1, dtype=np.int64)  # [R]
        self._left = np.zeros(1, dtype=np.int64)  # [R]
        # the loop step at which each was last located, and its position on that lane then (-1, NaN: none since it
        # was taken, or placed by `moveToXY` since): where it is is known without asking while it stays on the lane
        self._step_at = np.full(1, -1, dtype=np.int64)  # [R]
        self._pos_at = np.full(1, np.nan)  # [R] m
        self._row_length = np.zeros(0)  # [rows] each lane row's length (m; internal lanes too, 0: not on a lane)

    _ROW_ARRAYS = ("_commanded", "_route_len", "_index_edge", "_index", "_next_lanes", "_next_edge_id", "_next_limit",
                   "_lane_at", "_left", "_step_at", "_pos_at")  # fmt: skip

    def _new_row(self) -> int:
        if not self._spare:  # full: double (row 0 stays the defaults)
            n = len(self._route_len)
            for name in self._ROW_ARRAYS:
                a = getattr(self, name)
                setattr(self, name, np.concatenate([a, np.repeat(a[:1], n)]))
            self._routes += [()] * n
            self._spare.extend(range(2 * n - 1, n - 1, -1))
        return self._spare.pop()

    def rows_of(self, vids: list[str]) -> np.ndarray:
        """Each vehicle's row [n] of the per-vehicle state (0: neither taken nor located)."""
        return np.fromiter(map(self._row_of.get, vids, itertools.repeat(0)), np.int64, len(vids))

    # ---- ownership ---------------------------------------------------------------------------
    def take(self, vid: str) -> None:
        v = self.api.vehicle
        v.setSpeedMode(vid, 0)
        v.setLaneChangeMode(vid, 0)
        r = self._row_of.get(vid)
        if r is None:
            r = self._row_of[vid] = self._new_row()
        self._routes[r] = tuple(v.getRoute(vid))
        self._route_len[r] = len(self._routes[r])
        self._index_edge[r] = -1  # (its route index is read again, now with its route known)
        if not self._lane_at[r]:  # not located before: where it is, and the junction lane its back may be on
            self._lane_at[r], self._left[r] = self._entered_from(vid, self._routes[r])

    def _entered_from(self, vid: str, route: tuple[str, ...]) -> tuple[int, int]:
        """The lane row the vehicle is on and, where its back still reaches off the start of that normal lane,
        the row of the junction lane before it on the way from the route's previous edge (0: none), as
        `Located.left_row` has it for a vehicle located all along (measured: a learned truck handed to SUMO's
        driver on a junction's exit and taken again there lost it, and with it the layer's start of a
        vehicle standing where others may still be inside the junction behind it)."""
        v = self.api.vehicle
        lane = v.getLaneID(vid)
        row = int(self.lane_rows([lane])[0])
        if not row or lane.startswith(":") or v.getLanePosition(vid) >= v.getLength(vid):
            return row, 0
        ri = v.getRouteIndex(vid)
        if not 0 < ri < len(route):
            return row, 0
        prev, edge = route[ri - 1], route[ri]
        # the junction lanes from the previous edge into this lane, or (a lane change made since, with the back
        # still on the junction) into another lane of its edge: the nearest by lane index
        vias = [(abs(int(succ.rsplit("_", 1)[1]) - int(lane.rsplit("_", 1)[1])), via)
                for i in range(self.api.edge.getLaneNumber(prev))
                for succ, via in self.crossings.next_lanes(f"{prev}_{i}")
                if via and succ.rsplit("_", 1)[0] == edge]  # fmt: skip
        if not vias:
            return row, 0
        via = min(vias)[1]
        while after := self.crossings.after_wait(via):  # (a split at an inner waiting point: the last part)
            via = after
        return row, int(self.lane_rows([via])[0])

    def release(self, vid: str) -> None:
        """Hand the vehicle back to SUMO's car-following and lane changing."""
        v = self.api.vehicle
        self.forget(vid)
        v.setSpeed(vid, -1)
        v.setSpeedMode(vid, SPEED_MODE_DEFAULT)
        v.setLaneChangeMode(vid, LANE_CHANGE_MODE_DEFAULT)

    def forget(self, vid: str) -> None:
        """The vehicle left the simulation (or is handed back)."""
        r = self._row_of.pop(vid, None)
        if r is None:
            return
        for name in self._ROW_ARRAYS:
            a = getattr(self, name)
            a[r] = a[0]
        self._routes[r] = ()
        self._spare.append(r)

    # ---- topology caches ---------------------------------------------------------------------
    def lane_info(self, lane: str) -> LaneInfo | None:
        """LaneInfo of a lane id (None for "": not on a lane)."""
        row = self._lane_row.get(lane)
        return self._row_info[row if row is not None else self._add_row(lane)]

    def _add_row(self, lane: str) -> int:
        """Read a lane met for the first time (once) and give it a row of lane_columns() (0: no lane)."""
        info = None
        edge, _, idx = lane.rpartition("_")
        if edge and idx.isdigit():
            internal = edge.startswith(":")
            lanes = 1 if internal else int(self.api.edge.getLaneNumber(edge))
            info = LaneInfo(edge, int(idx), float(self.api.lane.getLength(lane)),
                            float(self.api.lane.getWidth(lane)), lanes, internal,
                            float(self.api.lane.getMaxSpeed(lane)))  # fmt: skip
        row = self._lane_row[lane] = len(self._row_info) if info is not None else 0
        if info is not None:
            self._row_info.append(info)
            self._row_lane.append(lane)
        return row

    def lanes_to(self, edge: str, next_edge: str) -> tuple[int, ...]:
        """Indices of `edge`'s lanes with a connection to `next_edge` (sorted)."""
        key = (edge, next_edge)
        idx = self._lanes_to.get(key)
        if idx is None:
            ok = []
            for i in range(int(self.api.edge.getLaneNumber(edge))):
                links = self.api.lane.getLinks(f"{edge}_{i}")
                if any(str(link[0]).rsplit("_", 1)[0] == next_edge for link in links):
                    ok.append(i)
            idx = self._lanes_to[key] = tuple(ok)
        return idx

    def edge_length(self, edge: str) -> float:
        """Length (m) of the edge's shortest lane (`edge_length_table`'s)."""
        e = self.edge_id(edge)
        return float(self.edge_length_table(np.array([e]))[e])

    # ---- per step ----------------------------------------------------------------------------
    def locate(self, vids: list[str], errors: tuple[type[BaseException], ...], step: int | None = None,
               speed: np.ndarray | None = None, dt: float = 0.0) -> Located:  # fmt: skip
        """Lane, position and route progress of each vehicle; a vehicle that raises one of `errors`
        (removed since the read) is marked absent.

        `step` (the loop's step count), `speed` [n] (m/s, each vehicle's speed now) and `dt` (s, the step):
        with SUMO's Euler update a vehicle advances by its new speed times the step, so one located at the
        step before is where it was plus that, to the bit, on the same lane, wherever that is short of the
        lane's end (by `KEEP_MARGIN_M`). SUMO changes no taken vehicle's lane (lane change mode 0) and
        moves it no other way. Only the others are asked for their lane and position: those not located at
        the step before (taken anew, placed by `moveToXY` since), those that may have reached the next
        lane, every one under the sublane model or the ballistic update. None: every vehicle is asked."""
        v = self.vehicle
        n = len(vids)
        ri = None  # the route indices: from the cache below, unless read here
        vr = self.rows_of(vids)  # [n]
        try:  # the common case, no vehicle gone: one bound getter per column
            if step is None or speed is None or self.lateral or not self.euler:
                pos = np.fromiter(map(v.getLanePosition, vids), np.float64, n)
                rows = self.lane_rows(list(map(v.getLaneID, vids)))
            else:
                rows = self._lane_at[vr]  # [n] where each was (row 0: nowhere known)
                self.lane_columns()  # (`take` may have met a lane since: `_row_length` must have every row)
                pos = self._pos_at[vr] + speed * dt  # [n] m (SUMO's own operations; NaN: not located then)
                kept = (self._step_at[vr] == step - 1) & (pos < self._row_length[rows] - KEEP_MARGIN_M)
                ask = np.flatnonzero(~kept)
                if len(ask):
                    asked = pick(vids, ask)
                    pos[ask] = np.fromiter(map(v.getLanePosition, asked), np.float64, len(ask))
                    rows[ask] = self.lane_rows(list(map(v.getLaneID, asked)))
            lat = np.fromiter(map(v.getLateralLanePosition, vids), np.float64, n) if self.lateral else np.zeros(n)
            present = np.ones(n, dtype=bool)
        except errors:  # some vehicle left since the read: find which, one by one
            lane_ids, pos, lat = [""] * n, np.zeros(n), np.zeros(n)
            ri, present = np.zeros(n, dtype=np.int64), np.ones(n, dtype=bool)
            for j, vid in enumerate(vids):
                try:
                    lane_ids[j] = v.getLaneID(vid)
                    pos[j], lat[j], ri[j] = v.getLanePosition(vid), v.getLateralLanePosition(vid), v.getRouteIndex(vid)
                except errors:
                    present[j] = False
            rows = self.lane_rows(lane_ids)
        rows[~present] = 0
        columns = self.lane_columns()
        edge = self._row_edge[rows]  # [n] edge ids
        for j in np.flatnonzero((vr == 0) & present).tolist():  # (located for the first time, not taken)
            vr[j] = self._row_of[vids[j]] = self._new_row()
        if ri is None:
            ri = self._route_indices(vids, vr, rows, edge)
        else:  # read one by one above: kept for the vehicles still there
            here = np.flatnonzero(present)
            self._keep_route_indices(vr[here], rows[here], edge[here], ri[here])
        nl = self._next_lanes[vr]
        nl[~present] = 0
        left = self._left_lanes(vr, rows, present, columns[1])
        here = vr[present]
        self._lane_at[here] = rows[present]  # (where each one is now: the start of the next step's `left_row` and advance)
        if step is not None:
            self._step_at[here], self._pos_at[here] = step, pos[present]
        return Located.of(present, self._row_info, rows, columns, pos, lat, ri, self._route_len[vr], nl, self._next_limit[vr],
                          vr, left)  # fmt: skip

    def _left_lanes(self, vr: np.ndarray, rows: np.ndarray, present: np.ndarray, internal: np.ndarray) -> np.ndarray:
        """`Located.left_row` [n] of the vehicles at rows `vr` [n] of the per-vehicle state, found on the lanes at
        `rows` [n] (`internal`: the lane columns' internal flags) after the lanes they were last located on
        (`locate` then keeps these)."""
        here = np.flatnonzero(present & (vr > 0))
        r, now = vr[here], rows[here]
        was = self._lane_at[r]
        off = np.flatnonzero((now != was) & (was > 0))  # drove onto another lane since
        self._left[r[off]] = np.where(internal[was[off]], was[off], 0)
        return self._left[vr] * present

    def _route_indices(self, vids: list[str], vr: np.ndarray, rows: np.ndarray, edge: np.ndarray) -> np.ndarray:
        """Route index [n] of each vehicle (all present; rows `vr` [n] of the per-vehicle state), on the lanes
        at `rows` [n] of lane_columns(), of the edges `edge` [n] (ids): SUMO is asked only for the vehicles
        whose edge changed since their last index was read (measured at 500 vehicles: a few a step
        instead of 500 calls)."""
        ri = self._index[vr]  # [n]
        ask = np.flatnonzero(self._index_edge[vr] != edge)
        if len(ask):
            ri[ask] = np.fromiter(map(self.vehicle.getRouteIndex, pick(vids, ask)), np.int64, len(ask))
            self._keep_route_indices(vr[ask], rows[ask], edge[ask], ri[ask])
        return ri

    def _keep_route_indices(self, vr: np.ndarray, rows: np.ndarray, edge: np.ndarray, ri: np.ndarray) -> None:
        """Remember the route indices `ri` [k] of the vehicles at rows `vr` [k] of the per-vehicle state
        (0, gone: nothing to remember), read on the lanes at `rows` [k] of the edges `edge` [k] (ids),
        and which lanes of those edges continue their routes."""
        for r, row, e, i in zip(vr.tolist(), rows.tolist(), edge.tolist(), ri.tolist()):
            if not r:
                continue
            info, route = self._row_info[row], self._routes[r]
            ok = self.lanes_to(info.edge, route[i + 1]) if info and not info.internal and i + 1 < len(route) else ()
            self._index_edge[r], self._index[r] = e, i
            self._next_lanes[r] = sum(1 << lane for lane in ok)
            nxt = route[i + 1] if 0 <= i < len(route) - 1 else ""
            self._next_edge_id[r] = self.edge_id(nxt) if nxt else 0
            self._next_limit[r] = self.lane_info(f"{nxt}_0").speed if nxt else math.inf  # (its first lane's)

    def lane_ids(self, rows: np.ndarray) -> list[str]:
        """The lane id of each row [n] of lane_columns() ("": not on a lane)."""
        return list(map(self._row_lane.__getitem__, rows.tolist()))

    def routes_at(self, vr: np.ndarray) -> list[tuple[str, ...]]:
        """The route of each vehicle at rows `vr` [n] (`Located.row`; as read when it was taken; () if not taken)."""
        return list(map(self._routes.__getitem__, vr.tolist()))

    def next_edges_at(self, vr: np.ndarray) -> list[str]:
        """The edge after the route index of each located vehicle at rows `vr` [n] (`Located.row`; "": its
        route ends there, or not known)."""
        return list(map(self._edge_names.__getitem__, self._next_edge_id[vr].tolist()))

    def next_edge_ids_at(self, vr: np.ndarray) -> np.ndarray:
        """`next_edges_at` as edge ids [n] (`edge_id`; 0: none)."""
        return self._next_edge_id[vr]

    def edge_id(self, edge: str) -> int:
        """The id of an edge (1, 2, ...; given when first asked for; `LinkTable` keys and lane rows' edges use it)."""
        got = self._edge_ids.get(edge)
        if got is None:
            got = self._edge_ids[edge] = len(self._edge_names)
            self._edge_names.append(edge)
        return got

    def edge_name(self, edge_id: int) -> str:
        """The edge of an id (`edge_id`; "": 0)."""
        return self._edge_names[edge_id]

    def edge_length_table(self, edge_ids: np.ndarray) -> np.ndarray:
        """The length of each edge's shortest lane [E] (m) by edge id, with those of `edge_ids` [n] read where they
        were not yet (once per edge; NaN: an edge not read yet, and id 0, no edge, which is skipped)."""
        if len(self._edge_len) < len(self._edge_names):
            self._edge_len = np.concatenate([self._edge_len, np.full(len(self._edge_names) - len(self._edge_len), np.nan)])
        new = np.isnan(self._edge_len[edge_ids]) & (edge_ids > 0)
        if new.any():  # (met for the first time)
            for e in set(edge_ids[new].tolist()):
                edge = self._edge_names[e]
                lanes = range(int(self.api.edge.getLaneNumber(edge)))
                self._edge_len[e] = min(self.api.lane.getLength(f"{edge}_{i}") for i in lanes)
        return self._edge_len

    def lane_rows(self, lane_ids: list[str]) -> np.ndarray:
        """Each lane's row [n] of lane_columns() (0: "", not on a lane); lanes met for the first time are read."""
        row_of = self._lane_row
        rows = np.fromiter(map(row_of.get, lane_ids, itertools.repeat(-1)), np.int64, len(lane_ids))
        new = np.flatnonzero(rows < 0)  # (most steps meet no new lane)
        if len(new):
            for lane in dict.fromkeys(lane_ids[j] for j in new.tolist()):  # first met, in order
                self._add_row(lane)
            rows[new] = [row_of[lane_ids[j]] for j in new.tolist()]
        return rows

    def lane_ends(self) -> LaneEnds:
        """What lies past the end of every lane met so far (`LaneEnds`), from SUMO's links (`Crossings`: one
        `getLinks` per normal lane not read before) and the junction each edge leaves (read once per edge)."""
        return LaneEnds.of(list(self._row_lane), self.crossings.next_lanes, self._from_junction)

    def _from_junction(self, edge: str) -> str:
        got = self._edge_from.get(edge)
        if got is None:
            got = self._edge_from[edge] = str(self.api.edge.getFromJunction(edge))
        return got

    def lane_columns(self) -> tuple[np.ndarray, ...]:
        """Per-lane arrays [rows] of every lane met so far (row 0: not on a lane): on a lane, internal,
        lane index on the edge (-1), length of a normal lane (0 internal), width (3.2 m), the edge's
        lane count (1), speed limit of a normal lane (inf internal). Extended by the rows of the lanes
        met since the last call, with their edge ids (a rebuild of every row took ~0.3 ms on a slowed
        host, on a third of the steps at 500 vehicles)."""
        new = self._row_info[len(self._row_edge) :]
        if new:
            edge = [0 if i is None else self.edge_id(i.edge) for i in new]
            added = (
                [i is not None for i in new],
                [i is not None and i.internal for i in new],
                [-1 if i is None else i.index for i in new],
                [0.0 if i is None or i.internal else i.length for i in new],
                [3.2 if i is None else i.width for i in new],
                [1 if i is None else i.lanes for i in new],
                [math.inf if i is None or i.internal else i.speed for i in new],
            )
            self._row_edge = np.concatenate([self._row_edge, np.array(edge, dtype=np.int64)])
            self._row_length = np.concatenate([self._row_length, [0.0 if i is None else i.length for i in new]])
            self._columns = tuple(np.concatenate([c, np.array(a, dtype=c.dtype)]) for c, a in zip(self._columns, added))
        return self._columns

    def plan_lanes(self, loc: Located, lateral: np.ndarray, lateral_ahead: np.ndarray, speed: np.ndarray,
                   length: np.ndarray) -> LanePlan:  # fmt: skip
        """The lane decision for moves whose targets lie `lateral` [n] m left of each vehicle now, and
        whose plans lie `lateral_ahead` [n] m left a second later (vehicles `length` [n] m long).

        A vehicle that has driven less than its length onto a normal lane is moved along it and stays on
        it, unless its route needs another lane before the end: SUMO keeps the lanes its back is still on,
        and takes its heading from its back to its front, only while it drives the vehicle itself. A
        `moveToXY` drops them, and the next step the vehicle points along the new lane. Measured on the
        grid: a 12 m truck just out of a right turn, moved by `moveToXY` because its turned body put the
        plan's point beside the lane, went 35 -> 90 -> 37 degrees in two steps, and its box swung 5 m
        into a car crossing behind it."""
        want, required, release, along, normal = _plan_lanes(
            loc.internal, loc.on_lane, loc.to_end, loc.lane_index, loc.width, loc.lane_count, loc.lat, loc.pos,
            loc.route_index, loc.route_len, loc.next_lanes, lateral, lateral_ahead, speed, length, self.euler, self.lateral,
        )  # fmt: skip
        return LanePlan(want, required, release, along, normal, loc.infos, loc.lane_row)

    def commanded(self, vids: list[str]) -> np.ndarray:
        """The last speed [n] (m/s) sent to each vehicle with `setSpeed` (NaN: none since it was taken)."""
        return self._commanded[self.rows_of(vids)]

    def commanded_at(self, vr: np.ndarray) -> np.ndarray:
        """`commanded` of the vehicles at rows `vr` [n] (`Located.row`)."""
        return self._commanded[vr]

    def lane_change_safe(self, vid: str, direction: int) -> bool:
        """SUMO's own safety check of a change by one lane to the left (+) or right (-)."""
        return bool(self.api.vehicle.couldChangeLane(vid, 1 if direction > 0 else -1))

    def move(self, vid: str, edge: str, lane: int, front_xy: list[float], speed: float) -> None:
        """Place the vehicle's front bumper at `front_xy` (network coordinates) in the next step."""
        v = self.api.vehicle
        speed = speed if speed > 0.0 else 0.0
        r = self._row_of.get(vid, 0)
        self._commanded[r] = np.nan  # (kept only once both calls went through)
        self._step_at[r], self._pos_at[r] = -1, np.nan  # (it may land on another lane: asked at the next locate)
        v.setSpeed(vid, speed)
        v.moveToXY(vid, edge, lane, front_xy[0], front_xy[1], self.invalid_angle, 1)
        if r:
            self._commanded[r] = speed

    def advance_all(self, vids: list[str], speeds: np.ndarray, errors: tuple[type[BaseException], ...],
                    vr: np.ndarray | None = None) -> list[int]:  # fmt: skip
        """Drive each vehicle `speeds` [n] (m/s, negative or NaN: 0) times dt along its lane and route in
        the next step (Euler update); returns the positions in `vids` of the vehicles that raised one
        of `errors` (gone). Only the commands that differ from a vehicle's last are sent. `vr` [n]: the
        vehicles' rows (`Located.row`; None: looked up)."""
        set_speed, commanded = self.vehicle.setSpeed, self._commanded
        vr = self.rows_of(vids) if vr is None else vr
        speeds = np.where(speeds > 0.0, speeds, 0.0)  # [n]
        rows = np.flatnonzero(speeds != commanded[vr])  # [k] the new commands
        ids, values = pick(vids, rows), speeds[rows]
        try:
            list(map(set_speed, ids, values.tolist()))  # a C-level loop: no frame per call
            commanded[vr[rows]] = values
            commanded[0] = np.nan  # (row 0, not taken, keeps no command)
            return []
        except errors:  # some vehicle left since the read: one by one, to find which
            failed = []
            for j, vid, speed, r in zip(rows.tolist(), ids, values.tolist(), vr[rows].tolist()):
                try:
                    set_speed(vid, speed)
                    commanded[r] = speed if r else np.nan
                except errors:
                    commanded[r] = np.nan
                    failed.append(j)
            return failed


def _i64(a) -> np.ndarray:
    return a if isinstance(a, np.ndarray) and a.dtype == np.int64 else np.asarray(a, dtype=np.int64)


@numba.njit(cache=True, error_model="numpy")
def table_get(keys: np.ndarray, values: np.ndarray, lane_row: int, edge_id: int, default: int) -> int:
    """`LinkTable.get` of one pair, from its `arrays` (a binary search of the sorted keys)."""
    key = (lane_row << 32) | edge_id
    lo, hi = 0, len(keys)
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    return values[lo] if lo < len(keys) and keys[lo] == key else default


@numba.njit(cache=True, error_model="numpy")
def _table_get(keys, values, lane_rows, edge_ids, default) -> np.ndarray:
    out = np.empty(len(lane_rows), np.int64)
    for i in range(len(lane_rows)):
        out[i] = table_get(keys, values, lane_rows[i], edge_ids[i], default)
    return out


@numba.njit(cache=True, error_model="numpy")
def along_own_lane(drift: float, sublanes: bool, euler: bool) -> bool:
    """Whether a target on the vehicle's own lane, `drift` m off its centre line (NaN: unknown), is written as a
    speed command (`along`): within `ALONG_LAT_M`, or anywhere without sublanes, where SUMO keeps every vehicle on
    its lane's centre line however far off it the plan puts it; only with the Euler update."""
    return (drift < ALONG_LAT_M or not sublanes) and euler


@numba.njit(cache=True, error_model="numpy")
def _plan_lanes(internal, on_lane, to_end, lane, width, count, lat, pos, route_index, route_len, next_lanes,
                lateral, lateral_ahead, speed, length, euler, sublanes) -> tuple[np.ndarray, ...]:  # fmt: skip
    """`Actuator.plan_lanes`' loop over the vehicles (the `Located` columns, then its arguments; see there):
    the hint lane, required, release, along and normal of each (`LanePlan`), with the same bits as the numpy
    calls it replaced: `plan_lanes` takes 25-28 us on 100 recorded steps of the bench's 500-vehicle grid,
    where those took 190-230 us a step in the loop."""
    n = len(on_lane)
    want, along = np.full(n, -1, np.int64), np.zeros(n, np.bool_)
    required, release, normal = np.zeros(n, np.bool_), np.zeros(n, np.bool_), np.zeros(n, np.bool_)
    for i in range(n):
        offset = lat[i] + lateral[i]  # m, the target's offset from the current lane's centre line
        normal[i] = on_lane[i] and not internal[i]
        entering = normal[i] and pos[i] < length[i]  # its back still on the lanes behind
        if normal[i]:
            nearest = lane[i] + np.int64(np.rint(offset / width[i]))  # the lane nearest the target
            want[i] = lane[i] if entering else min(max(nearest, 0), count[i] - 1)
        near_end = normal[i] and to_end[i] < DECISION_MIN_M + DECISION_TIME_S * speed[i]
        release[i] = near_end and route_index[i] == route_len[i] - 1 and route_len[i] > 0
        # a decision to make: near a lane's end, or leaving the lane (staying far from its end needs none),
        # where some lane of this edge continues the route
        ok = next_lanes[i]  # bit mask
        if normal[i] and route_index[i] + 1 < route_len[i] and (near_end or want[i] != lane[i]) and ok != 0:
            required[i] = (ok >> lane[i]) & 1 == 0
            # near the end, a target lane that does not continue the route becomes the nearest that does
            if near_end and (ok >> want[i]) & 1 == 0:
                best, w = 64, want[i]
                for bit in range(64):  # (ties: the lower)
                    if (ok >> bit) & 1 == 1 and abs(bit - w) < best:
                        best, want[i] = abs(bit - w), bit
        # the plan a second ahead shows a lane change in progress, as long as that second is spent on
        # this lane (further on, the lateral offset is the turn at the junction, which SUMO's internal
        # lane already drives)
        stays = to_end[i] > speed[i] * AHEAD_S + AHEAD_MARGIN_M
        own, ahead = abs(offset), abs(lat[i] + lateral_ahead[i]) if stays else 0.0
        drift = own if own >= ahead or own != own else ahead  # m (np.maximum's NaN)
        along[i] = on_lane[i] and (internal[i] or (want[i] == lane[i] and (entering or along_own_lane(drift, sublanes, euler)))) and euler
    return want, required, release, along, normal
