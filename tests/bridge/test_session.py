import types

import libsumo

from bridge.scenario import load_scenario
from bridge.session import HOT_VEHICLE_CALLS, BoundCalls, SessionOptions, SumoSession, VehicleCalls


def test_vehicle_calls_under_libsumo_are_the_compiled_functions_and_read_the_same(grid_cfg):
    """Every hot call is bound to libsumo's compiled function (not its Python wrapper) and reads what
    the wrapper reads; a call outside the hot set is the domain's own."""
    scenario = load_scenario(grid_cfg)
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        for _ in range(150):
            sim.step()
        calls, v = VehicleCalls(sim.api), sim.api.vehicle
        for name in HOT_VEHICLE_CALLS:
            assert getattr(calls, name) is getattr(libsumo._libsumo, f"vehicle_{name}")
        ids = v.getIDList()
        assert len(ids) > 5
        for vid in ids:
            assert calls.getPosition(vid) == v.getPosition(vid)
            assert calls.getAngle(vid) == v.getAngle(vid)
            assert calls.getSpeed(vid) == v.getSpeed(vid)
            assert calls.getLaneID(vid) == v.getLaneID(vid)
            assert calls.getLanePosition(vid) == v.getLanePosition(vid)
            assert calls.getRouteIndex(vid) == v.getRouteIndex(vid)
            assert calls.getSpeedWithoutTraCI(vid) == v.getSpeedWithoutTraCI(vid)
            assert calls.getJunctionFoes(vid, 60.0) == v.getJunctionFoes(vid, 60.0)
            assert calls.getNextLinks(vid) == v.getNextLinks(vid)
            assert calls.getNextTLS(vid) == v.getNextTLS(vid)
            found, wrapped = calls.getLeader(vid, 50.0), v.getLeader(vid, 50.0)
            assert found == wrapped or (found == ("", -1.0) and wrapped is None)  # libsumo's legacy None
        assert calls.getRoute(ids[0]) == v.getRoute(ids[0])  # not a hot call: the domain's
        lights = BoundCalls(sim.api, "trafficlight", ("getRedYellowGreenState",))
        assert lights.getRedYellowGreenState is libsumo._libsumo.trafficlight_getRedYellowGreenState
        tls = sim.api.trafficlight.getIDList()
        assert tls
        for t in tls:
            assert lights.getRedYellowGreenState(t) == sim.api.trafficlight.getRedYellowGreenState(t)


def test_vehicle_calls_without_libsumo_use_the_domains_own():
    """Over TraCI (a connection with no compiled module) each call is the vehicle domain's."""
    domain = types.SimpleNamespace(**{name: (lambda *a, n=name: n) for name in (*HOT_VEHICLE_CALLS, "getRoute")})
    calls = VehicleCalls(types.SimpleNamespace(vehicle=domain))
    for name in (*HOT_VEHICLE_CALLS, "getRoute"):
        assert getattr(calls, name)("veh0") == name
