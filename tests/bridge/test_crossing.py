import libsumo
import pytest

from bridge.config import RunConfig
from bridge.crossing import Crossings
from bridge.loop import Loop
from bridge.session import sumo_binary


@pytest.fixture
def grid_lane(grid_cfg):
    libsumo.start([str(sumo_binary()), "-c", str(grid_cfg), "--no-step-log", "true"])
    try:
        yield libsumo.lane
    finally:
        libsumo.close()


def test_a_left_turn_crosses_the_junction_in_two_parts_with_a_waiting_point_between(grid_lane):
    """On the bundled grid a car from the east turning left at C1 enters `:C1_7_0`, waits at its end for
    the oncoming traffic and goes on through `:C1_17_0`, whose foes include the oncoming straight lanes;
    a car going straight enters one lane and does not wait inside."""
    cx = Crossings(grid_lane)
    assert cx.entered("right1C1_1", "C1C0") == ":C1_7_0"
    assert cx.after_wait(":C1_7_0") == ":C1_17_0"
    assert {":C1_13_0", ":C1_13_1"} <= set(cx.foes(":C1_17_0"))  # straight on from the west
    assert cx.entered("right1C1_1", "C1B1") == ":C1_5_1"
    assert cx.after_wait(":C1_5_1") == ""
    assert cx.entered("right1C1_1", "nowhere") == ""


def test_no_learned_car_drives_onto_a_junction_lane_it_could_still_wait_for_while_a_foe_of_it_is_taken(grid_cfg, tmp_path,
                                                                                                       straight):
    """Every vehicle learned, each planning to gain 1.5 m/s^2 whatever lies ahead, over 1,500 steps of the
    grid. At each step, a car whose next junction lane (entered from its lane's end towards its route's
    next edge, or past the inner waiting point it is on) has a foe lane with a vehicle on it, and that
    can still stop comfortably before it (4.5 m/s^2, `safety.safe_speed`), must not be on that junction
    lane at the next step. With the crossing rule no car is; without it (its answer replaced by "nothing
    to wait for") some are (measured: 4), so the check can fail. The rule reads which lanes are taken
    from where the loop located every vehicle; where it did not locate them all (some are SUMO's), it
    asks SUMO: made to ask here too, it gives the same answer."""
    import numpy as np

    from bridge import safety

    def entries_it_had_to_wait_for(name: str, rule: bool, ask_sumo: bool = False) -> int:
        cx = Crossings(libsumo.lane)
        must_wait: dict[str, str] = {}  # vehicle -> the junction lane it had to wait for, a step ago
        bad = 0

        def on_step(k, st):
            nonlocal bad, must_wait
            lanes = {v: libsumo.vehicle.getLaneID(v) for v in libsumo.vehicle.getIDList()}
            bad += sum(lanes.get(vid) == lane for vid, lane in must_wait.items())
            taken, must_wait = set(lanes.values()), {}
            for vid, lane in lanes.items():
                to_end = libsumo.lane.getLength(lane) - libsumo.vehicle.getLanePosition(vid)
                if lane.startswith(":"):
                    ahead = cx.after_wait(lane)
                else:
                    route, ri = libsumo.vehicle.getRoute(vid), libsumo.vehicle.getRouteIndex(vid)
                    ahead = cx.entered(lane, route[ri + 1]) if ri + 1 < len(route) else ""
                if not ahead or not taken.intersection(cx.foes(ahead)):
                    continue
                v = libsumo.vehicle.getSpeed(vid)
                if safety.safe_speed(np.array([to_end - safety.STOP_MARGIN_M]), np.zeros(1), np.array([4.5]),
                                     np.ones(1))[0] >= v - 4.5 * 0.1:  # fmt: skip
                    must_wait[vid] = ahead

        cfg = RunConfig(scenario=str(grid_cfg), policy="cv", steps=1500, fcd=False, out=str(tmp_path / name),
                        progress=False).validate()  # fmt: skip
        loop = Loop(cfg, policy=straight(lambda v: v, lambda v: np.full(len(v), 1.5)), on_step=on_step)
        if not rule:
            loop._crossing_wait = lambda act, api, loc, sel, everyone: np.full(len(sel), np.inf)
        if ask_sumo:
            located = loop._crossing_wait
            loop._crossing_wait = lambda act, api, loc, sel, everyone: located(act, api, loc, sel, False)
        loop.run()
        return bad

    assert entries_it_had_to_wait_for("without", rule=False) > 0
    assert entries_it_had_to_wait_for("with", rule=True) == 0
    assert entries_it_had_to_wait_for("asked", rule=True, ask_sumo=True) == 0
