from pathlib import Path

import numpy as np

from bridge.actuate import Actuator, LinkTable
from bridge.loop import Loop
from bridge.scenario import load_scenario
from bridge.session import SessionOptions, SumoSession

NETWORKS = Path(__file__).resolve().parents[2] / "networks"


class _Counting:
    """A SUMO call that records the arguments of every call it passes on."""

    def __init__(self, fn):
        self.fn, self.sent = fn, []

    def __call__(self, *args):
        self.sent.append(args)
        return self.fn(*args)


def test_a_speed_command_equal_to_the_last_is_not_sent_again_and_still_holds(grid_cfg):
    """SUMO keeps a `setSpeed` until the next one, so `advance_all` sends only the commands that
    differ from a vehicle's last: a vehicle told to stand twice gets one command and stands on; a
    new speed is sent and driven; a vehicle handed back and taken again gets its command anew."""
    scenario = load_scenario(grid_cfg)
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        for _ in range(150):
            sim.step()
        api = sim.api
        ids = [v for v in api.vehicle.getIDList() if api.vehicle.getSpeed(v) > 2.0][:4]  # SUMO's would drive on
        assert len(ids) == 4
        act = Actuator(api)
        counting = act.vehicle.setSpeed = _Counting(act.vehicle.setSpeed)
        for vid in ids:
            act.take(vid)
        errors = Loop._traci_errors()
        assert act.advance_all(ids, np.zeros(4), errors) == []
        assert len(counting.sent) == 4
        for _ in range(20):  # stand for 2 s on a single command each
            assert act.advance_all(ids, np.zeros(4), errors) == []
            sim.step()
        assert len(counting.sent) == 4
        assert [api.vehicle.getSpeed(v) for v in ids] == [0.0] * 4
        speeds = np.array([0.0, 0.5, 0.0, 0.5])
        act.advance_all(ids, speeds, errors)
        assert counting.sent[4:] == [(ids[1], 0.5), (ids[3], 0.5)]
        sim.step()
        assert [api.vehicle.getSpeed(v) for v in ids] == speeds.tolist()
        act.release(ids[0])
        act.take(ids[0])
        act.advance_all(ids, speeds, errors)
        assert counting.sent[6:] == [(ids[0], 0.0)]


def _located(sim, act: Actuator, steps: int):
    """Step the simulation `steps` times; after each, forget the vehicles gone and locate the others: yields the
    ids of the vehicles there, the set of those gone since the last step and `act.locate` of the ids."""
    errors, known = Loop._traci_errors(), set()
    for _ in range(steps):
        sim.step()
        ids = list(sim.api.vehicle.getIDList())
        gone = known - set(ids)
        for vid in gone:
            act.forget(vid)
        known = set(ids)
        yield ids, gone, act.locate(ids, errors)


def test_route_indices_are_asked_of_sumo_only_when_a_vehicles_edge_changes_and_always_match(grid_cfg):
    """Over 300 steps of the grid (SUMO's drivers, vehicles coming and going), the located route index
    of every vehicle is SUMO's at every step, while SUMO is asked only for vehicles whose edge
    changed (a junction's internal edge counts as an edge)."""
    scenario = load_scenario(grid_cfg)
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api = sim.api
        act = Actuator(api)
        asked = act.vehicle.getRouteIndex = _Counting(act.vehicle.getRouteIndex)
        located = 0
        for ids, _gone, loc in _located(sim, act, 300):
            assert loc.route_index.tolist() == [api.vehicle.getRouteIndex(v) for v in ids]
            located += len(ids)
        assert located > 2000
        assert len(asked.sent) < 0.1 * located


def test_a_vehicle_located_at_each_step_is_asked_where_it_is_only_where_it_may_have_left_its_lane(tmp_path, monkeypatch):
    """With every vehicle learned (the loop's own moves), each located lane and position is SUMO's at every
    step, to the bit, on the grid and the roundabout, while SUMO is asked for those of a small part of the
    vehicles located: the others advanced by their speed times the step, short of their lane's end."""
    import libsumo

    from bridge.config import RunConfig

    seen = {"located": 0, "wrong": 0}
    asked: list[_Counting] = []
    locate = Actuator.locate

    def checked(self, vids, errors, step=None, speed=None, dt=0.0):
        if not asked:
            asked.append(_Counting(self.vehicle.getLanePosition))
            self.vehicle.getLanePosition = asked[0]
        loc = locate(self, vids, errors, step, speed, dt)
        here = np.flatnonzero(loc.present).tolist()
        lanes = self.lane_ids(loc.lane_row[here])
        seen["located"] += len(here)
        seen["wrong"] += sum(lane != libsumo.vehicle.getLaneID(vids[j]) or loc.pos[j] != libsumo.vehicle.getLanePosition(vids[j])
                             for j, lane in zip(here, lanes))  # fmt: skip
        return loc

    monkeypatch.setattr(Actuator, "locate", checked)
    for net, steps in (("grid", 400), ("roundabout", 400)):
        asked.clear()
        seen.update(located=0, wrong=0)
        cfg = RunConfig(scenario=str(NETWORKS / net / f"{net}.sumocfg"), policy="cv", steps=steps, fcd=False,
                        out=str(tmp_path / net), progress=False).validate()  # fmt: skip
        Loop(cfg).run()
        assert seen["located"] > 3000 and seen["wrong"] == 0, (net, seen)
        assert len(asked[0].sent) < 0.2 * seen["located"], (net, len(asked[0].sent), seen)


def test_a_vehicle_that_may_have_reached_its_lanes_end_or_was_not_located_at_the_step_before_is_asked(grid_cfg):
    """`locate` keeps a lane and advances the position only for a vehicle located at the step before whose
    advance ends short of its lane's end: given a speed that would take it past the end every vehicle is
    asked, as after a step without a locate; one placed by `moveToXY` is asked at the next (it may land on
    another lane). Every answer is SUMO's."""
    scenario = load_scenario(grid_cfg)
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        for _ in range(150):
            sim.step()
        api = sim.api
        ids = list(api.vehicle.getIDList())[:10]
        act, errors = Actuator(api, lateral=False), Loop._traci_errors()  # (no sublanes: lanes are kept)
        for vid in ids:
            act.take(vid)
        asked = act.vehicle.getLanePosition = _Counting(act.vehicle.getLanePosition)

        def located(step, speed=None):
            before = len(asked.sent)
            now = np.array([api.vehicle.getSpeed(v) for v in ids])
            loc = act.locate(ids, errors, step, now if speed is None else speed, 0.1)
            assert act.lane_ids(loc.lane_row) == [api.vehicle.getLaneID(v) for v in ids]
            assert loc.pos.tolist() == [api.vehicle.getLanePosition(v) for v in ids]
            return [a[0] for a in asked.sent[before:]]

        calls = []
        for step, speed in ((0, None), (1, None), (2, np.full(len(ids), 1e4)), (4, None), (5, None)):  # (none at 3)
            act.advance_all(ids, np.full(len(ids), 1.0), errors)
            sim.step()
            calls.append(len(located(step, speed)))
        assert calls[0] == calls[2] == calls[3] == len(ids)
        assert calls[1] < len(ids) and calls[4] < len(ids)
        x, y = api.vehicle.getPosition(ids[0])  # (placed where it is: on the same lane, so asked, and again kept)
        act.move(ids[0], api.vehicle.getRoadID(ids[0]), api.vehicle.getLaneIndex(ids[0]), [x, y], 1.0)
        sim.step()
        assert ids[0] in located(6)
        sim.step()
        assert ids[0] not in located(7)


def test_a_link_table_gives_each_pairs_value_and_the_default_for_pairs_it_has_none_for():
    """`LinkTable` keeps one value per (lane row, edge id) pair: pairs added in any order, in several
    calls, are found among others of the same lane row or edge id; pairs never added get the default."""
    t = LinkTable()
    assert t.get(np.array([1, 2]), np.array([3, 4]), -2).tolist() == [-2, -2]  # (empty)
    t.add(np.array([5, 1, 5]), np.array([7, 9, 2]), np.array([10, 11, 12]))
    t.add(np.array([2**20]), np.array([1]), np.array([13]))
    got = t.get(np.array([1, 5, 5, 5, 2**20, 1, 0]), np.array([9, 2, 7, 9, 1, 7, 0]), -1)
    assert got.tolist() == [11, 12, 10, -1, 13, -1, -1]
    assert t.get(np.zeros(0, np.int64), np.zeros(0, np.int64), -1).tolist() == []


def test_the_per_vehicle_rows_follow_the_vehicles_taken_and_a_reused_row_starts_clean():
    """Over 900 steps of the roundabout, each new vehicle taken and commanded, the longest-held handed back
    every 10 steps (it drives on as SUMO's and leaves) and each one gone forgotten: the actuator's
    per-vehicle rows never outnumber twice the most vehicles taken at once (they are reused, not grown
    with the run), and a vehicle that gets the row of one handed back keeps none of its state (no
    command, its own route, its own route index). Every located vehicle's next route edge is SUMO's, also as
    an edge id."""
    scenario = load_scenario(NETWORKS / "roundabout" / "roundabout.sumocfg")
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api = sim.api
        act = Actuator(api)
        errors, taken, seen, most, reused = Loop._traci_errors(), [], set(), 0, 0
        freed: set[int] = set()
        for k in range(900):
            sim.step()
            ids = set(api.vehicle.getIDList())
            for vid in [v for v in taken if v not in ids]:
                taken.remove(vid)
                act.forget(vid)
            if k % 10 == 0 and taken:
                freed.add(act._row_of[taken[0]])
                act.release(taken.pop(0))
            for vid in sorted(ids - seen):
                act.take(vid)
                taken.append(vid)
                row = act._row_of[vid]
                if row in freed:  # a row that held another vehicle
                    freed.discard(row)
                    reused += 1
                    assert np.isnan(act.commanded([vid])[0]), vid
                    assert act.routes_at(np.array([row])) == [tuple(api.vehicle.getRoute(vid))]
            seen |= ids
            most = max(most, len(taken))
            loc = act.locate(taken, errors)
            assert loc.route_index.tolist() == [api.vehicle.getRouteIndex(v) for v in taken]
            nxt = [r[i + 1] if i + 1 < len(r) else "" for r, i in zip(map(api.vehicle.getRoute, taken), loc.route_index)]
            assert act.next_edges_at(loc.row) == nxt  # (and as edge ids)
            assert [act.edge_name(e) for e in act.next_edge_ids_at(loc.row).tolist()] == nxt
            assert act.advance_all(taken, np.full(len(taken), 5.0), errors) == []
        assert reused >= 10 and len(act._route_len) <= 2 * most + 1, (reused, len(act._route_len), most)


def _turn(a: float, b: float) -> float:
    """Degrees between two headings."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


def test_a_truck_not_yet_wholly_on_its_lane_is_moved_along_it_since_a_move_to_xy_would_turn_it(grid_cfg):
    """SUMO takes a vehicle's heading from its back to its front while it keeps the lanes the back is on.
    A `moveToXY` onto the new lane drops them: a 12 m truck just out of a turn then points along the new
    lane at once. So `plan_lanes` moves such a vehicle along its lane even with its plan's point beside
    it (a turned body puts it there), while one wholly on its lane is moved sideways as planned."""
    scenario = load_scenario(grid_cfg)
    errors = Loop._traci_errors()
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api, act = sim.api, Actuator(sim.api)
        v, found = api.vehicle, None
        for _ in range(3000):  # a truck whose front has just left a junction after a turn
            sim.step()
            for vid in v.getIDList():
                lane = v.getLaneID(vid)
                if (v.getLength(vid) > 10.0 and not lane.startswith(":") and 0.2 < v.getLanePosition(vid) < 3.0
                        and v.getSpeed(vid) > 1.0):  # fmt: skip
                    heading = v.getAngle(vid)  # degrees clockwise from north
                    (x0, y0), (x1, y1) = api.lane.getShape(lane)[:2]
                    along = np.degrees(np.arctan2(x1 - x0, y1 - y0)) % 360.0  # the lane's, the same way
                    if _turn(heading, along) > 20.0:
                        found = (vid, lane, heading, along)
                        break
            if found:
                break
        assert found, "no truck came out of a turn"
        vid, lane, heading, lane_dir = found
        act.take(vid)
        loc = act.locate([vid], errors)
        length = np.array([v.getLength(vid)])
        beside = np.array([1.0])  # m left of the vehicle: more than ALONG_LAT_M
        plan = act.plan_lanes(loc, beside, beside, np.array([v.getSpeed(vid)]), length)
        assert plan.along[0] and plan.hint_lane[0] == loc.lane_index[0]
        wholly = act.plan_lanes(loc, beside, beside, np.array([v.getSpeed(vid)]), np.array([0.1]))
        assert not wholly.along[0]
        # what the rule avoids: the same truck placed with moveToXY at its own front points along the lane
        x, y = v.getPosition(vid)
        v.moveToXY(vid, lane.rsplit("_", 1)[0], int(lane.rsplit("_", 1)[1]), x, y, act.invalid_angle, 1)
        sim.step()
        turned = v.getAngle(vid)
        assert _turn(turned, lane_dir) < 2.0 and _turn(turned, heading) > 18.0


def test_a_plan_beside_the_centre_line_of_the_own_lane_is_a_move_along_it_without_sublanes(grid_cfg):
    """Without SUMO's sublane model a vehicle stays on its lane's centre line whatever `moveToXY` is given, so a
    plan 1 m beside it on its own lane is written as a speed command; with sublanes, as a `moveToXY`."""
    scenario = load_scenario(grid_cfg)
    errors = Loop._traci_errors()
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        for _ in range(150):
            sim.step()
        v = sim.api.vehicle
        vid = next(x for x in v.getIDList() if not v.getLaneID(x).startswith(":")
                   and v.getLength(x) < v.getLanePosition(x) < 20.0)  # (wholly on a normal lane, far from its end)
        beside, speed = np.array([1.0]), np.array([v.getSpeed(vid)])  # (1 m left: more than ALONG_LAT_M)
        for sublanes, along in ((False, True), (True, False)):
            act = Actuator(sim.api, lateral=sublanes)
            act.take(vid)
            loc = act.locate([vid], errors)
            plan = act.plan_lanes(loc, beside, beside, speed, np.array([v.getLength(vid)]))
            assert plan.along[0] == along and plan.hint_lane[0] == loc.lane_index[0], sublanes


def test_a_located_vehicle_knows_the_junction_lane_it_drove_off_last(grid_cfg):
    """Over 600 steps of the grid (SUMO's drivers), each located vehicle's `left_row` is the junction lane it
    was on when last located on another lane, or none where it came from a normal lane or was first
    located where it is: the crossing rule takes a junction lane as taken while a vehicle's back is still
    on it."""
    scenario = load_scenario(grid_cfg)
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api = sim.api
        act = Actuator(api)
        expect: dict[str, str] = {}  # vehicle -> the junction lane it drove off last ("": none)
        last: dict[str, str] = {}  # vehicle -> its lane when last located
        left_junction = 0
        for ids, gone, loc in _located(sim, act, 600):
            for vid in gone:
                expect.pop(vid, None)
                last.pop(vid, None)
            for vid, lane in zip(ids, act.lane_ids(loc.lane_row)):
                if vid in last and last[vid] != lane:
                    expect[vid] = last[vid] if last[vid].startswith(":") else ""
                    left_junction += bool(expect[vid]) and not lane.startswith(":")
                last[vid] = lane
            assert act.lane_ids(loc.left_row) == [expect.get(v, "") for v in ids]
        assert left_junction > 30  # (vehicles driving off a junction onto a normal lane)


def test_a_vehicle_taken_with_its_back_still_on_a_junction_lane_knows_that_lane_as_one_located_all_along(grid_cfg):
    """Over 600 steps of the grid (SUMO's drivers), a vehicle taken for the first time (or again, after a hand-back)
    just off a junction, its back still on the junction lane it drove off, has that lane as its `left_row` at
    once, as it has for an actuator that located it all along: the layer starts a vehicle standing where others
    may still be inside the junction behind it only where it knows that (measured: a learned truck handed to
    SUMO's driver on the arterial and taken again there stood at the junction's exit, and a SUMO car stuck on
    the junction behind it was hit there)."""
    scenario = load_scenario(grid_cfg)
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        api = sim.api
        act = Actuator(api)
        errors, checked = Loop._traci_errors(), 0
        for ids, _gone, loc in _located(sim, act, 600):
            length = np.array([api.vehicle.getLength(v) for v in ids])
            for j in np.flatnonzero((loc.left_row > 0) & ~loc.internal & (loc.pos < length)).tolist():
                fresh = Actuator(api)
                fresh.take(ids[j])
                again = fresh.locate([ids[j]], errors)
                assert fresh.lane_ids(again.left_row) == act.lane_ids(loc.left_row[j : j + 1]), ids[j]
                fresh.release(ids[j])
                checked += 1
        assert checked > 30
