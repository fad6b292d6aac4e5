import math
from pathlib import Path

import numpy as np

from bridge.route import RouteAhead, route_points
from bridge.scenario import load_scenario
from bridge.session import SessionOptions, SumoSession
from model.scene import ROUTE_AHEAD_M

NETWORKS = Path(__file__).resolve().parents[2] / "networks"


def _frame_xy(api, vid):
    """Front bumper (network m) and unit heading of a vehicle, from SUMO's position and angle."""
    x, y = api.vehicle.getPosition(vid)
    a = math.radians(90.0 - api.vehicle.getAngle(vid))
    return np.array([x, y]), np.array([math.cos(a), math.sin(a)])


def test_route_points_lie_ahead_on_the_edges_of_each_vehicles_route(grid_cfg):
    """Every valid point, mapped back onto the network by SUMO, is on an edge of the vehicle's route
    still to come (or a junction's internal lane), and the first lies 3 m ahead of the front bumper."""
    scenario = load_scenario(grid_cfg)
    on_route = checked = first = 0
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api = sim.api
        ahead = RouteAhead(api, np.zeros(2))
        for k in range(400):
            sim.step()
            if k % 50 or k == 0:
                continue
            ids = list(api.vehicle.getIDList())
            xy, valid = route_points(ahead, ids)
            for j, vid in enumerate(ids):
                route, ri = api.vehicle.getRoute(vid), api.vehicle.getRouteIndex(vid)
                for p in xy[j][valid[j]]:
                    edge = api.simulation.convertRoad(float(p[0]), float(p[1]), False, "passenger")[0]
                    on_route += edge.startswith(":") or edge in route[ri:]
                    checked += 1
                front, _ = _frame_xy(api, vid)
                if valid[j, 0] and not api.vehicle.getLaneID(vid).startswith(":"):
                    to_end = api.lane.getLength(api.vehicle.getLaneID(vid)) - api.vehicle.getLanePosition(vid)
                    if to_end > ROUTE_AHEAD_M[0] + 1:  # (on a straight lane: 3 m along it)
                        assert abs(np.linalg.norm(xy[j, 0] - front) - ROUTE_AHEAD_M[0]) < 0.05, vid
                        first += 1
    assert checked > 1000 and on_route == checked and first > 30


def test_route_points_turn_where_the_route_turns_at_the_next_junction(grid_cfg):
    """A vehicle whose route turns left (right) at the end of its lane has its points 30 m past the
    junction far to its left (right); one going straight on has them ahead."""
    scenario = load_scenario(grid_cfg)
    seen = {"l": 0, "r": 0, "s": 0}
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api = sim.api
        ahead = RouteAhead(api, np.zeros(2))
        for k in range(600):
            sim.step()
            if k % 20:
                continue
            ids = list(api.vehicle.getIDList())
            xy, valid = route_points(ahead, ids)
            for j, vid in enumerate(ids):
                lane = api.vehicle.getLaneID(vid)
                route, ri = api.vehicle.getRoute(vid), api.vehicle.getRouteIndex(vid)
                if lane.startswith(":") or ri + 2 >= len(route):
                    continue
                dirs = [link[6] for link in api.lane.getLinks(lane) if link[0].rpartition("_")[0] == route[ri + 1]]
                to_end = api.lane.getLength(lane) - api.vehicle.getLanePosition(vid)
                k_past = int(np.searchsorted(ROUTE_AHEAD_M, to_end + 30.0))
                if not dirs or dirs[0] not in seen or k_past >= len(ROUTE_AHEAD_M) or not valid[j, k_past]:
                    continue
                front, heading = _frame_xy(api, vid)
                d = xy[j, k_past] - front
                side = heading[0] * d[1] - heading[1] * d[0]  # m, left positive
                if dirs[0] == "l":
                    assert side > 10.0, vid
                elif dirs[0] == "r":
                    assert side < -10.0, vid
                else:
                    assert abs(side) < 4.0, vid
                seen[dirs[0]] += 1
    assert min(seen.values()) >= 5, seen


def test_kept_paths_give_the_points_of_fresh_ones_and_their_slots_follow_the_vehicles(tmp_path):
    """The per-vehicle paths are an optimisation only: the points equal those of a RouteAhead made
    afresh at the same step; slots of vehicles gone are reused, so they never outnumber the most
    vehicles asked for at once."""
    scenario = load_scenario(NETWORKS / "roundabout" / "roundabout.sumocfg")
    most = 0
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api = sim.api
        kept = RouteAhead(api, np.array([10.0, -5.0]))
        for k in range(900):
            sim.step()
            if k % 5:
                continue
            ids = list(api.vehicle.getIDList())
            most = max(most, len(ids))
            xy, valid = route_points(kept, ids)
            if k % 100 == 0:
                xy0, valid0 = route_points(RouteAhead(api, np.array([10.0, -5.0])), ids)
                assert np.array_equal(valid, valid0)
                # (the same up to where samples 1 m apart cut a corner of a lane's shape: at most 0.35 m)
                np.testing.assert_allclose(xy, xy0, atol=0.36)
                assert np.abs(xy - xy0).mean() < 2e-3
    assert most > 10 and kept._used <= most and len(kept._slot) == len(ids)


def test_the_points_ahead_lie_whole_samples_apart_as_the_query_assumes():
    """`RouteAhead.points` reads one sample index and one fraction per vehicle: that is exact only
    while every distance of `ROUTE_AHEAD_M` is a whole number of `SAMPLE_M` samples."""
    from bridge import route

    assert np.array_equal(route._AHEAD_SAMPLES * route.SAMPLE_M, np.asarray(route.ROUTE_AHEAD_M))
    assert route._AHEAD_SAMPLES[-1] <= route.PATH_SAMPLES - 1


def test_a_vehicle_driving_on_along_its_path_keeps_it_until_it_leaves_it(grid_cfg):
    """A path is made again when a vehicle changes lane off it, not each time it drives on onto the path's
    next lane: on the grid each vehicle enters 4 lanes in 600 steps on average, and its path is made
    about once. The points from the kept paths are those of fresh ones."""

    class Counting(RouteAhead):
        made = 0

        def _path(self, *args):
            self.made += 1
            return super()._path(*args)

    scenario = load_scenario(grid_cfg)
    seen, entries, last = set(), 0, {}
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api = sim.api
        kept = Counting(api, np.zeros(2))
        for _ in range(600):
            sim.step()
            ids = list(api.vehicle.getIDList())
            for vid in ids:
                lane = api.vehicle.getLaneID(vid)
                entries += last.get(vid) != lane
                last[vid] = lane
            seen.update(ids)
            xy, valid = route_points(kept, ids)
        xy0, valid0 = route_points(RouteAhead(api, np.zeros(2)), ids)
    assert entries >= 3 * len(seen) and kept.made <= 1.5 * len(seen), (len(seen), entries, kept.made)
    assert np.array_equal(valid, valid0)
    np.testing.assert_allclose(xy, xy0, atol=0.36)  # (1 m samples cut a lane shape's corners: see above)


def test_lanes_found_by_key_give_the_points_of_lanes_found_by_id():
    """`points` given a number per lane (`lane_keys`, as the loop passes the actuator's lane rows) gives
    the points it gives from the lane ids alone, step by step as lanes are first met."""
    scenario = load_scenario(NETWORKS / "roundabout" / "roundabout.sumocfg")
    key_of: dict[str, int] = {"": 0}
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api = sim.api
        by_id, by_key = RouteAhead(api, np.zeros(2)), RouteAhead(api, np.zeros(2))
        compared = 0
        for _ in range(400):
            sim.step()
            ids = list(api.vehicle.getIDList())
            lanes = [api.vehicle.getLaneID(v) for v in ids]
            pos = np.array([api.vehicle.getLanePosition(v) for v in ids])
            routes = [tuple(api.vehicle.getRoute(v)) for v in ids]
            ri = np.array([api.vehicle.getRouteIndex(v) for v in ids], dtype=np.int64)
            keys = np.array([key_of.setdefault(lane, len(key_of) * 7) for lane in lanes], dtype=np.int64)
            xy0, valid0 = by_id.points(ids, lanes, pos, routes, ri)
            xy1, valid1 = by_key.points(ids, lanes, pos, routes, ri, lane_keys=keys)
            assert np.array_equal(valid0, valid1) and np.array_equal(xy0, xy1)
            compared += int(valid0.sum())
    assert compared > 10_000 and len(key_of) > 20
