"""Each vehicle's route ahead as points on the lanes it will drive (`SceneTensors.agent_route`).

SUMO knows every vehicle's route; the model otherwise has to guess at every junction where a car
goes. The lanes ahead are found from SUMO's own links (`lane.getLinks`, read once per lane): from the
vehicle's lane, or where that lane does not lead to the route's next edge the nearest lane of its
edge that does, through the junction's internal lanes onto the next edge, and so on along the route.
The centre lines of those lanes are joined into one polyline, sampled every `SAMPLE_M` metres from
where the vehicle is and kept per vehicle until it changes lane, route or has driven far enough
along it that the samples run short. Each query then reads the points `ROUTE_AHEAD_M` ahead of every
vehicle with one vectorised gather.
"""

from __future__ import annotations

import itertools
import operator
from collections.abc import Sequence

import numpy as np

from model.scene import ROUTE_AHEAD_M

SAMPLE_M = 1.0  # spacing of a vehicle's kept path samples (m)
PATH_SAMPLES = 512  # samples kept per vehicle (a path reaches this many SAMPLE_M from where it was made)
_AHEAD = np.asarray(ROUTE_AHEAD_M, dtype=np.float64)  # [R] m
_REACH_M = float(_AHEAD[-1])
_AHEAD_SAMPLES = np.round(_AHEAD / SAMPLE_M).astype(np.int64)  # [R] (ROUTE_AHEAD_M are whole samples apart: tested)
_KEPT = PATH_SAMPLES + 1  # samples made per path: one beyond, which the last point's interpolation reads
# A path is kept while the vehicle is at most _STEPS - 2 samples past its first one (after that, its furthest
# point would need samples beyond the path): each point of ROUTE_AHEAD_M is kept at each of those places
_STEPS = PATH_SAMPLES - int(_AHEAD_SAMPLES[-1]) + 1
_AT = np.arange(_STEPS)[:, None] + _AHEAD_SAMPLES  # [_STEPS, R] the sample of point r, k samples along the path


class RouteAhead:
    """Route points of vehicles, in the scene frame (network coordinates minus `origin`).

    Per vehicle it keeps one path in a slot: the route points at each whole sample along it ([_STEPS, R, 2],
    point-major, so that a query reads two rows of R points per vehicle, not 2 R scattered samples: after
    the model's inference evicts the caches, the scattered reads cost ~0.6 ms a step at 500 vehicles).
    Slots of vehicles not asked for in a call are freed, so memory follows the vehicles present, not the
    length of the run.
    """

    def __init__(self, api, origin: np.ndarray):
        self.api = api
        self.origin = np.asarray(origin, dtype=np.float64)
        self._shapes: dict[str, tuple[np.ndarray, float]] = {}  # lane -> (shape [n, 2] m, geometric length m)
        self._links: dict[str, tuple[tuple[str, str], ...]] = {}  # lane -> ((to lane, via lane), ...)
        self._lane_count: dict[str, int] = {}  # edge -> lanes
        self._links_onto: dict[tuple[str, str], tuple[tuple[str, str], ...]] = {}  # (lane, edge) -> its links onto it
        self._toward: dict[tuple[str, str], str] = {}  # (lane, edge) -> `_towards`
        self._lane_id: dict[str, int] = {"": 0}  # lane -> id (0: off any lane), in the order met
        self._scale_of = np.zeros(1)  # [lane ids] geometric length / SUMO's length of each lane (0: "")
        self._id_of_key = np.full(0, -1, dtype=np.int64)  # [keys] lane id of each `lane_keys` value (-1: not yet)
        self._slot: dict[str, int] = {}  # vehicle -> slot
        self._spare: list[int] = []  # freed slots
        self._used = 0  # slots handed out so far (the rest of the arrays is spare capacity)
        # per slot: the lane (id) and route index the vehicle was last seen on along its path, and the route
        # that path was made for (-1 / None: none yet)
        self._slot_lane = np.zeros(0, dtype=np.int64)  # [C]
        self._ri = np.zeros(0, dtype=np.int64)  # [C]
        self._route: list[Sequence[str] | None] = []
        self._xy = np.zeros((0, _STEPS, len(_AHEAD), 2), dtype=np.float32)  # [C, _STEPS, R, 2] scene frame
        self._reach = np.zeros(0)  # [C] m of valid path from its first sample
        self._start = np.zeros(0)  # [C] m, geometric position on the lane of the first sample
        self._base = np.zeros(0)  # [C] m, where the lane the vehicle was last seen on begins on its path
        self._begins: list[dict | None] = []  # per slot: (lane id, route index) -> m where it begins on the path

    # ---- SUMO's topology, read once per lane ----------------------------------------------------
    def _shape(self, lane: str) -> tuple[np.ndarray, float]:
        """The lane's centre line [n, 2] (network m) and its geometric length (m)."""
        got = self._shapes.get(lane)
        if got is None:
            shape = np.asarray(self.api.lane.getShape(lane), dtype=np.float64)[:, :2]
            geometric = float(np.linalg.norm(np.diff(shape, axis=0), axis=1).sum()) if len(shape) > 1 else 0.0
            length = float(self.api.lane.getLength(lane))
            got = self._shapes[lane] = (shape, geometric)
            self._lane_id[lane] = len(self._scale_of)
            self._scale_of = np.append(self._scale_of, geometric / length if length > 0 else 1.0)
        return got

    def _links_of(self, lane: str) -> tuple[tuple[str, str], ...]:
        got = self._links.get(lane)
        if got is None:
            got = self._links[lane] = tuple((str(k[0]), str(k[4])) for k in self.api.lane.getLinks(lane))
        return got

    def _links_to(self, lane: str, edge: str) -> tuple[tuple[str, str], ...]:
        """The links of `lane` onto `edge`: (to lane, via lane), in SUMO's order (kept per lane and edge)."""
        got = self._links_onto.get((lane, edge))
        if got is None:
            got = tuple(k for k in self._links_of(lane) if k[0].rpartition("_")[0] == edge)
            self._links_onto[lane, edge] = got
        return got

    def _towards(self, lane: str, edge: str) -> str:
        """`lane`, or where it has no link to `edge` the nearest lane of its edge that has (itself if none)."""
        got = self._toward.get((lane, edge))
        if got is not None:
            return got
        got = lane
        if not self._links_to(lane, edge):
            own, _, idx = lane.rpartition("_")
            n = self._lane_count.get(own)
            if n is None:
                n = self._lane_count[own] = int(self.api.edge.getLaneNumber(own))
            ok = [i for i in range(n) if self._links_to(f"{own}_{i}", edge)]
            if ok and idx.isdigit():
                got = f"{own}_{min(ok, key=lambda i: (abs(i - int(idx)), i))}"
        self._toward[lane, edge] = got
        return got

    def lanes_ahead(self, lane: str, route: Sequence[str], route_index: int, need_m: float) -> list[tuple[str, int]]:
        """The lanes a vehicle on `lane` drives next along `route` (at `route_index`), its own (or the one
        it must change to) first, until they are `need_m` long (geometric) or the route ends; each with
        the route index SUMO gives a vehicle on it (a junction's internal lane: that of the edge before)."""
        edge_i = route_index + 1  # the next route edge to reach
        internal = lane.startswith(":")
        cur = lane if internal or edge_i >= len(route) else self._towards(lane, route[edge_i])
        seq, total = [(cur, route_index)], self._shape(cur)[1]
        while total < need_m:
            links = self._links_of(cur)
            if not internal:
                if edge_i >= len(route):
                    break
                links = self._links_to(cur, route[edge_i])
            if not links:
                break
            to, via = links[0]
            nxt = via or to
            internal = nxt.startswith(":")
            if not internal:  # onto the next route edge: on the lane that goes on along the route
                edge = nxt.rpartition("_")[0]
                edge_i = route.index(edge, route_index) + 1 if edge in route[route_index:] else len(route)
                if edge_i < len(route):
                    nxt = self._towards(nxt, route[edge_i])
            seq.append((nxt, edge_i - 1))
            total += self._shape(nxt)[1]
            cur = nxt
        return seq

    def _path(self, lane: str, pos_m: float, route: Sequence[str],
              route_index: int) -> tuple[np.ndarray, float, float, dict]:  # fmt: skip
        """The route points [_STEPS, R, 2] (scene frame) at each whole sample along the route from a vehicle's
        place on `lane` (`pos_m` along it, SUMO's length), the m of the route from there, that place
        (geometric m), and where each lane of the path starts along it: (lane id, route index) -> geometric m."""
        start = pos_m * self._scale_of[self._lane_id[lane]]
        lanes = self.lanes_ahead(lane, route, route_index, start + (PATH_SAMPLES - 1) * SAMPLE_M)
        pieces = [self._shape(x)[0] for x, _ in lanes]
        joined = np.concatenate(pieces)  # [N, 2] every lane's shape, one after the other
        count = np.fromiter(map(len, pieces), np.int64, len(pieces))  # [lanes]
        begin = np.cumsum(count) - count  # [lanes] row of each lane's first point in joined
        # (a lane that starts where the last ends drops that point: a segment of no length stalls interp)
        keep = np.ones(len(joined), dtype=bool)
        keep[begin[1:][np.abs(joined[begin[1:]] - joined[begin[1:] - 1]).max(1) < 1e-6]] = False
        pts = joined[keep]  # [n, 2]
        first = np.cumsum(keep)[begin] - 1  # [lanes] row in pts of each lane's first point (or of the last's end)
        d = np.diff(pts, axis=0)
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])  # [n] m
        begins = {}  # (a lane that comes twice, on a route that loops, is found at its first time)
        for (x, ri), at in zip(lanes, cum[first].tolist()):
            begins.setdefault((self._lane_id[x], ri), at)
        start = min(start, float(cum[-1]))
        s = start + np.arange(_KEPT) * SAMPLE_M  # [_KEPT] m
        xy = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], -1) - self.origin
        return xy.astype(np.float32)[_AT], float(cum[-1]) - start, start, begins

    # ---- per query ------------------------------------------------------------------------------
    def points(self, vids: Sequence[str], lanes: Sequence[str], pos: np.ndarray, routes: Sequence[Sequence[str]],
               route_index: np.ndarray,
               lane_keys: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """`SceneTensors.agent_route` [n, R, 2] f32 and its validity [n, R] of the vehicles `vids` [n] on
        `lanes` [n] ("": off any lane, no points) at `pos` [n] m (SUMO's lane position, front bumper) on
        `routes` [n] at `route_index` [n]. A vehicle's path is made again only where its lane, route
        index or route changed, or it drove so far along it that the samples run short. `lane_keys` [n]
        (optional): a number >= 0 per lane, the same for a lane in every call (`Located.lane_row`), which
        finds the lanes without a lookup by id (measured at 500 vehicles in the loop: ~0.1 ms a step)."""
        n = len(vids)
        slots = np.fromiter(map(self._slot.get, vids, itertools.repeat(-1)), np.int64, n)  # [n]
        new = np.flatnonzero(slots < 0).tolist()
        if len(self._slot) != n - len(new):  # some vehicle asked for before is not asked for now
            self._free(vids)
        for j in new:
            slots[j] = self._slot[vids[j]] = self._new_slot()
        if lane_keys is None:
            lane = np.fromiter(map(self._lane_id.get, lanes, itertools.repeat(-1)), np.int64, n)  # [n] ids
        else:
            if n and lane_keys.max() >= len(self._id_of_key):
                grow = np.full(max(2 * len(self._id_of_key), int(lane_keys.max()) + 1), -1, dtype=np.int64)
                grow[: len(self._id_of_key)] = self._id_of_key
                self._id_of_key = grow
            lane = self._id_of_key[lane_keys]  # [n] ids
        for j in np.flatnonzero(lane < 0).tolist():  # a lane (or its key) met for the first time
            got = self._lane_id.get(lanes[j])
            if got is None:
                self._shape(lanes[j])
                got = self._lane_id[lanes[j]]
            lane[j] = got
            if lane_keys is not None:
                self._id_of_key[lane_keys[j]] = got
        geo = np.asarray(pos, dtype=np.float64) * self._scale_of[lane]  # [n] m, geometric position on the lane
        sl = slots.tolist()
        same = (self._slot_lane[slots] == lane) & (self._ri[slots] == route_index)  # [n] where last seen
        kept = list(map(self._route.__getitem__, sl))
        route_kept = np.fromiter(map(operator.is_, kept, routes), bool, n)  # [n] (the same object: equal)
        for j in np.flatnonzero(~route_kept).tolist():
            route_kept[j] = kept[j] is not None and tuple(kept[j]) == tuple(routes[j])  # (equal, not the same object)
        same &= route_kept
        # a vehicle that has driven on onto a later lane of its path keeps the path, from where that lane
        # begins on it (measured on the 500-vehicle bench grid: most paths were made again for that alone)
        for j in np.flatnonzero(~same & route_kept).tolist():
            slot, key = sl[j], (int(lane[j]), int(route_index[j]))
            begins = self._begins[slot]
            if begins is not None and key in begins:
                self._slot_lane[slot], self._ri[slot], self._base[slot] = key[0], key[1], begins[key]
                same[j] = True
        rel = self._base[slots] + geo - self._start[slots]  # [n] m from each path's first sample
        redo = np.flatnonzero(~same | (rel + _REACH_M > (PATH_SAMPLES - 1) * SAMPLE_M))  # (or the samples run short)
        for j in redo.tolist():
            slot, ri = sl[j], int(route_index[j])
            self._slot_lane[slot], self._ri[slot], self._route[slot] = lane[j], ri, routes[j]
            self._base[slot] = 0.0
            if lanes[j]:
                self._xy[slot], self._reach[slot], self._start[slot], self._begins[slot] = self._path(
                    lanes[j], float(pos[j]), routes[j], ri)  # fmt: skip
            else:
                self._reach[slot], self._begins[slot] = -1.0, None
        if len(redo):
            rel[redo] = geo[redo] - self._start[slots[redo]]
        s = np.maximum(rel, 0.0)  # [n] m from each path's first sample
        valid = s[:, None] + _AHEAD <= self._reach[slots, None]  # [n, R]
        # the points are whole samples apart (`_AHEAD_SAMPLES`): one sample and one fraction per vehicle
        q = s / SAMPLE_M  # [n] samples
        first = q.astype(np.int64)  # [n]
        f = (q - first).astype(np.float32)[:, None]  # [n, 1]
        # (kept paths have first <= _STEPS - 2, see `redo`; the bound keeps any other read in its own slot)
        at = slots * _STEPS + np.minimum(first, _STEPS - 2)  # [n] rows of flat
        # each point's (x, y) read as one complex64: one gather and one multiply per point, not two
        # (measured at 500 vehicles: 59 us against 110)
        flat = self._xy.reshape(-1, len(_AHEAD) * 2).view(np.complex64)  # [C * _STEPS, R]
        a, b = np.take(flat, at, axis=0), np.take(flat, at + 1, axis=0)  # [n, R] x2
        b -= a
        b *= f  # (a real factor: each part scaled alone)
        b += a  # a + (b - a) f
        xy = b.view(np.float32).reshape(n, len(_AHEAD), 2)  # [n, R, 2] f32
        xy *= valid[..., None]  # (0 where not valid)
        return xy, valid

    def _new_slot(self) -> int:
        if self._spare:
            return self._spare.pop()
        c = self._used
        if c == len(self._reach):  # full: double
            grow = max(64, c)
            self._xy = np.concatenate([self._xy, np.zeros((grow, *self._xy.shape[1:]), np.float32)])
            self._reach = np.concatenate([self._reach, np.full(grow, -1.0)])
            self._start = np.concatenate([self._start, np.zeros(grow)])
            self._base = np.concatenate([self._base, np.zeros(grow)])
            self._begins += [None] * grow
            self._ri = np.concatenate([self._ri, np.full(grow, -1, np.int64)])
            self._slot_lane = np.concatenate([self._slot_lane, np.full(grow, -1, np.int64)])
            self._route += [None] * grow
        self._used += 1
        return c

    def _free(self, vids: Sequence[str]) -> None:
        """Free the slots of vehicles not among `vids` (gone, or no longer asked for)."""
        keep = set(vids)
        for vid in [v for v in self._slot if v not in keep]:
            slot = self._slot.pop(vid)
            self._slot_lane[slot], self._route[slot], self._begins[slot] = -1, None, None  # (made again when next used)
            self._spare.append(slot)


def route_points(ahead: RouteAhead, vids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """`RouteAhead.points` of the vehicles `vids`, asked of SUMO (lane, position, route and route index:
    four calls each, for the recorder's windows; the loop finds the same from its survey)."""
    v = ahead.api.vehicle
    lanes = [v.getLaneID(vid) for vid in vids]
    pos = np.fromiter((v.getLanePosition(vid) for vid in vids), np.float64, len(vids))
    routes = [tuple(v.getRoute(vid)) for vid in vids]
    ri = np.fromiter((v.getRouteIndex(vid) for vid in vids), np.int64, len(vids))
    return ahead.points(vids, lanes, pos, routes, ri)

