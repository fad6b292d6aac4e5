from pathlib import Path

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


def test_reading_every_lane_up_front_gives_the_answers_of_reading_each_when_first_asked(grid_lane):
    """`Crossings.read_lane` (the loop calls it for every lane before the first step) keeps what a read of
    each lane when first asked finds, in SUMO's own links: for every lane of the bundled grid, every edge its
    links lead to and one they do not."""
    ahead, lazy = Crossings(grid_lane), Crossings(grid_lane)
    lanes = [x for x in grid_lane.getIDList() if not x.startswith(":") or grid_lane.getLinks(x)]
    for lane in lanes:
        ahead.read_lane(lane)
    asked = 0
    for lane in lanes:
        links = grid_lane.getLinks(lane)
        if lane.startswith(":"):
            inner = [k for k in links if str(k[4]).startswith(":")]
            want = (str(inner[0][4]), str(inner[0][5])) if inner else ("", "")
            assert (ahead.after_wait(lane), ahead.wait_state(lane)) == want == (lazy.after_wait(lane), lazy.wait_state(lane))
            continue
        for edge in {str(link[0]).rpartition("_")[0] for link in links} | {"nowhere"}:
            onto = [k for k in links if str(k[0]).rpartition("_")[0] == edge]
            want = (str(onto[0][4]), str(onto[0][5])) if onto else ("", "")
            assert (ahead.entered(lane, edge), ahead.entry_state(lane, edge)) == want == \
                (lazy.entered(lane, edge), lazy.entry_state(lane, edge))  # fmt: skip
            asked += 1
    assert asked > 100 and any(ahead.after_wait(x) for x in lanes if x.startswith(":"))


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
            loop._crossing_wait = lambda act, api, loc, sel, *rest: np.full(len(sel), np.inf)
        if ask_sumo:
            located = loop._crossing_wait
            loop._crossing_wait = lambda *args: located(*args[:-1], None)  # (`lanes` not known: SUMO is asked)
        loop.run()
        return bad

    assert entries_it_had_to_wait_for("without", rule=False) > 0
    assert entries_it_had_to_wait_for("with", rule=True) == 0
    assert entries_it_had_to_wait_for("asked", rule=True, ask_sumo=True) == 0


ARTERIAL_NET = Path(__file__).resolve().parents[2] / "networks" / "arterial" / "arterial.net.xml"
TURNER = """<routes>
    <vType id="car" length="5.00" minGap="2.50" maxSpeed="50.00" accel="2.6" decel="4.5" sigma="0"/>
    <vType id="truck" length="12.00" minGap="2.50" maxSpeed="30.00" accel="1.3" decel="4.0" sigma="0" vClass="truck"/>
    <vehicle id="left" type="car" depart="0.00" departLane="1" departPos="225" departSpeed="2">
        <route edges="J2_J3 J3_N3"/>
    </vehicle>
    <vehicle id="{other}" type="{other_type}" depart="0.00" departLane="{lane}" departPos="{pos}" departSpeed="{speed}">
        <route edges="J4_J3 J3_J2"/>
    </vehicle>
</routes>
"""


def _j3_trace(tmp_path, straight, name: str, patch=None, **vehicle) -> list[dict[str, tuple[str, float, float]]]:
    """Every step's (lane, position, speed) of a learned left-turner creeping (2 m/s) into the arterial's
    priority junction J3 and of one other learned vehicle (`vehicle`: `TURNER`'s fields) coming the other
    way straight on; no collision. `patch(loop)` may switch a part of the loop off."""
    import numpy as np

    (tmp_path / f"{name}.rou.xml").write_text(TURNER.format(**vehicle))
    cfg_path = tmp_path / f"{name}.sumocfg"
    cfg_path.write_text(f'<configuration><input><net-file value="{ARTERIAL_NET}"/><route-files value="{name}.rou.xml"/>'
                        '</input><time><begin value="0"/><step-length value="0.1"/></time></configuration>')  # fmt: skip
    trace = []

    def on_step(k, st):
        v = libsumo.vehicle
        trace.append({x: (v.getLaneID(x), v.getLanePosition(x), v.getSpeed(x)) for x in v.getIDList()})

    cfg = RunConfig(scenario=str(cfg_path), policy="cv", steps=400, fcd=False, out=str(tmp_path / name),
                    progress=False).validate()  # fmt: skip
    # a vehicle slower than 6 m/s plans towards 2 m/s, a faster one keeps its speed
    creep = straight(lambda v: v, lambda v: np.where(v > 6.0, 0.0, np.clip(2.0 - v, -3.0, 1.5)))
    loop = Loop(cfg, policy=creep, on_step=on_step)
    if patch is not None:
        patch(loop)
    assert loop.run()["events"]["collisions"] == 0
    return trace


@pytest.mark.parametrize("oncoming_pos", [135.0, 149.6])
def test_a_learned_car_waiting_inside_a_junction_lets_an_arriving_learned_car_on_the_major_road_pass_first(
        tmp_path, straight, oncoming_pos):  # fmt: skip
    """Two learned cars at the arterial's priority junction J3: one creeping (2 m/s) into a left turn, whose
    inner waiting point it reaches about when the other, oncoming at 11.5 m/s on the major road, reaches
    the junction. SUMO lets the turner drive on to just short of the conflict point, past its waiting point,
    while the oncoming car is too close to stop; with the crossing rule's arrivals left out both stood on the
    junction for good (measured: locked at both departures). With them the turner waits at its waiting point,
    the oncoming car passes without slowing, and then the turner turns."""
    oncoming = dict(other="oncoming", other_type="car", lane=1, pos=oncoming_pos, speed=11.5)

    def no_arrivals(loop):
        loop._arriving = lambda *args: []

    locked = _j3_trace(tmp_path, straight, "without", no_arrivals, **oncoming)[300]  # 30 s in: both still on the junction
    assert {v: lane.startswith(":") and speed < 0.1 for v, (lane, _, speed) in locked.items()} == {"left": True, "oncoming": True}
    trace = _j3_trace(tmp_path, straight, "with", **oncoming)
    car = [step["oncoming"] for step in trace if "oncoming" in step]
    through = next(k for k, (lane, _, _) in enumerate(car) if lane.startswith("J3_J2"))  # off the junction
    assert min(speed for _, _, speed in car[: through + 1]) > 11.0  # never slowed for the turner
    waited = [step["left"] for step in trace[:through]]
    assert all(lane in ("J2_J3_1", ":J3_13_0") for lane, _, _ in waited)  # not past its waiting point before
    assert any(step.get("left", ("",))[0] == "J3_N3_0" for step in trace)  # and then turned


def test_a_learned_car_waits_at_its_waiting_point_while_a_trucks_back_is_still_on_a_junction_lane_it_crosses(
        tmp_path, straight, monkeypatch):  # fmt: skip
    """At the arterial's J3 a learned 12 m truck goes straight through at 2 m/s on the outer lane, while a learned
    left-turner waits at its inner waiting point for it. Once the truck's front is off the junction its last
    metres are still on the junction lane the turner crosses: with vehicles' backs left out the turner drove on
    into its second part beside them (measured: 46 steps), with them it waits until the truck's back is off
    too, and then turns."""
    import numpy as np

    from bridge.actuate import Actuator

    truck = dict(other="truck", other_type="truck", lane=0, pos=225, speed=2.0)

    def beside(trace) -> int:  # steps with the turner past its waiting point while the truck's back is on the junction
        return sum(1 for st in trace if "truck" in st and "left" in st and st["left"][0] == ":J3_15_0"
                   and st["truck"][0].startswith("J3_J2") and st["truck"][1] < 12.0)  # fmt: skip

    # (the loop makes its actuator inside the run: its class is told no vehicle drove off a junction lane)
    monkeypatch.setattr(Actuator, "_left_lanes", lambda self, vr, rows, present, internal: np.zeros(len(vr), np.int64))
    assert beside(_j3_trace(tmp_path, straight, "without", **truck)) > 0
    monkeypatch.undo()
    trace = _j3_trace(tmp_path, straight, "with", **truck)
    assert beside(trace) == 0
    assert any(step.get("left", ("",))[0] == "J3_N3_0" for step in trace)  # and then turned
