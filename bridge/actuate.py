"""The only place that moves vehicles in SUMO (DESIGN.md section 8 lists what SUMO really does).

- A learned vehicle is taken with `setSpeedMode(0)` and `setLaneChangeMode(0)` once; then each step
  `setSpeed(v)` and `moveToXY(..., keepRoute=1)`: the move replaces that step's car-following, the
  route is kept, and the reported speed equals `v`.
- The angle passed to `moveToXY` is SUMO's "invalid" value: with a real angle, SUMO's map matching
  refused to leave an internal junction lane for the next route edge (measured: the vehicle stopped
  at the internal lane's end); without it, matching is by position along the route.
- The lane hint keeps the model's lateral choice (the lane nearest its target) but, near the end of
  an edge, only among lanes that connect to the next edge of the route: SUMO obeys a lane hint even
  when it leads nowhere, and a vehicle on a lane without a connection stops at the lane's end.
- A vehicle under `moveToXY` never arrives, so it is released to SUMO shortly before its route ends.
"""

from __future__ import annotations

import logging

import traci.constants as tc

log = logging.getLogger(__name__)

SPEED_MODE_DEFAULT = 31  # SUMO's default speed mode (all checks on)
LANE_CHANGE_MODE_DEFAULT = 1621  # SUMO's default lane change mode
DECISION_TIME_S = 3.0  # within this many seconds of an edge's end, the lane must continue the route
DECISION_MIN_M = 25.0
LANE_WIDTH_M = 3.2  # lateral offset per lane when turning the model's lateral target into a lane index


class Actuator:
    """Takes, moves and releases vehicles; caches the lane topology it needs as it goes."""

    def __init__(self, api):
        self.api = api
        self.invalid_angle = float(tc.INVALID_DOUBLE_VALUE)
        self._routes: dict[str, tuple[str, ...]] = {}
        self._lane_len: dict[str, float] = {}
        self._lanes_to: dict[tuple[str, str], tuple[int, ...]] = {}
        self._lane_count: dict[str, int] = {}

    # ---- ownership ---------------------------------------------------------------------------
    def take(self, vid: str) -> None:
        v = self.api.vehicle
        v.setSpeedMode(vid, 0)
        v.setLaneChangeMode(vid, 0)
        self._routes[vid] = tuple(v.getRoute(vid))

    def release(self, vid: str) -> None:
        """Hand the vehicle back to SUMO's car-following and lane changing."""
        v = self.api.vehicle
        self._routes.pop(vid, None)
        v.setSpeed(vid, -1)
        v.setSpeedMode(vid, SPEED_MODE_DEFAULT)
        v.setLaneChangeMode(vid, LANE_CHANGE_MODE_DEFAULT)

    def forget(self, vid: str) -> None:
        """The vehicle left the simulation."""
        self._routes.pop(vid, None)

    # ---- topology caches ---------------------------------------------------------------------
    def lane_length(self, lane: str) -> float:
        n = self._lane_len.get(lane)
        if n is None:
            n = self._lane_len[lane] = float(self.api.lane.getLength(lane))
        return n

    def lane_count(self, edge: str) -> int:
        n = self._lane_count.get(edge)
        if n is None:
            n = self._lane_count[edge] = int(self.api.edge.getLaneNumber(edge))
        return n

    def lanes_to(self, edge: str, next_edge: str) -> tuple[int, ...]:
        """Indices of `edge`'s lanes with a connection to `next_edge` (sorted)."""
        key = (edge, next_edge)
        idx = self._lanes_to.get(key)
        if idx is None:
            ok = []
            for i in range(self.lane_count(edge)):
                links = self.api.lane.getLinks(f"{edge}_{i}")
                if any(str(link[0]).rsplit("_", 1)[0] == next_edge for link in links):
                    ok.append(i)
            idx = self._lanes_to[key] = tuple(ok)
        return idx

    # ---- per step ----------------------------------------------------------------------------
    def where(self, vid: str) -> tuple[str, int, float, int]:
        """(edge or internal-lane edge, lane index, position on lane m, route index) of a vehicle."""
        v = self.api.vehicle
        lane = v.getLaneID(vid)
        edge, _, idx = lane.rpartition("_")
        return edge, int(idx) if idx.isdigit() else -1, float(v.getLanePosition(vid)), int(v.getRouteIndex(vid))

    def near_route_end(self, vid: str, edge: str, lane_index: int, pos: float, route_index: int, speed: float) -> bool:
        route = self._routes.get(vid, ())
        if not route or route_index != len(route) - 1 or edge.startswith(":"):
            return False
        remaining = self.lane_length(f"{edge}_{lane_index}") - pos
        return remaining < DECISION_MIN_M + DECISION_TIME_S * speed

    def lane_hint(
        self, vid: str, edge: str, lane_index: int, pos: float, route_index: int, lateral_m: float, speed: float
    ) -> tuple[str, int]:
        """Edge and lane index to hint for a move whose target lies `lateral_m` left of the current lane."""
        if edge.startswith(":") or lane_index < 0:
            return "", -1  # on a junction: the route decides the next lane
        n = self.lane_count(edge)
        want = min(max(lane_index + round(lateral_m / LANE_WIDTH_M), 0), n - 1)
        route = self._routes.get(vid, ())
        if route_index + 1 < len(route):
            remaining = self.lane_length(f"{edge}_{lane_index}") - pos
            if remaining < DECISION_MIN_M + DECISION_TIME_S * speed:
                ok = self.lanes_to(edge, route[route_index + 1])
                if ok and want not in ok:
                    want = min(ok, key=lambda i: abs(i - want))
        return edge, want

    def lane_required(self, vid: str, edge: str, lane_index: int, route_index: int) -> bool:
        """True when the current lane does not continue the route (the vehicle must change lanes)."""
        route = self._routes.get(vid, ())
        if route_index + 1 >= len(route) or edge.startswith(":"):
            return False
        ok = self.lanes_to(edge, route[route_index + 1])
        return bool(ok) and lane_index not in ok

    def lane_change_safe(self, vid: str, direction: int) -> bool:
        """SUMO's own safety check of a change by one lane to the left (+) or right (-)."""
        return bool(self.api.vehicle.couldChangeLane(vid, 1 if direction > 0 else -1))

    def move(self, vid: str, edge: str, lane: int, front_xy: list[float], speed: float) -> None:
        """Place the vehicle's front bumper at `front_xy` (network coordinates) in the next step."""
        v = self.api.vehicle
        v.setSpeed(vid, speed if speed > 0.0 else 0.0)
        v.moveToXY(vid, edge, lane, front_xy[0], front_xy[1], self.invalid_angle, 1)
