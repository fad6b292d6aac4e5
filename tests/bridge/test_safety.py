import numpy as np
import pytest

from bridge import safety
from model.metrics import (
    box_overlaps,
    centres_overlap,
    centres_separation,
    pair_axes,
    pair_extents,
    pair_turns,
)


def _limits(n):
    return dict(accel=np.full(n, 2.6), decel=np.full(n, 4.5), emergency_decel=np.full(n, 9.0),
                max_speed=np.full(n, 30.0), tau=np.full(n, 1.0))  # fmt: skip


def test_free_road_plan_passes_unchanged():
    env = safety.Surroundings(np.array([np.inf]), np.array([0.0]), np.array([np.inf]))
    v, cause = safety.guard_speed(np.array([10.0]), np.array([10.2]), env, 0.1, **_limits(1))
    assert v.tolist() == [10.2] and cause.tolist() == [safety.OK]


def test_close_leader_and_red_light_clamp_the_speed():
    env = safety.Surroundings(np.array([1.0, np.inf]), np.array([0.0, 0.0]), np.array([np.inf, 0.5]))
    v, cause = safety.guard_speed(np.array([3.0, 3.0]), np.array([3.0, 3.0]), env, 0.1, **_limits(2))
    assert (v < 3.0).all()
    assert cause.tolist() == [safety.LEADER, safety.SIGNAL]


def test_a_creep_within_the_tolerance_is_still_held_at_a_red_stop_line():
    # standing at the stop line (stop distance 0): a 0.03 m/s plan would cross it by 3 mm a step
    env = safety.Surroundings(np.array([np.inf]), np.array([0.0]), np.array([0.0]))
    v, cause = safety.guard_speed(np.array([0.0]), np.array([0.03]), env, 0.1, **_limits(1))
    assert v.tolist() == [0.0] and cause.tolist() == [safety.OK]  # held, but not counted


def test_near_a_junction_the_margin_over_sumos_driver_applies_only_while_that_driver_goes():
    inf = np.full(3, np.inf)
    # SUMO's driver: speeding up from 3 m/s / waiting at standstill / braking from 5 m/s
    env = safety.Surroundings(inf, np.zeros(3), inf, sumo_speed=np.array([3.2, 0.0, 4.6]))
    v, cause = safety.guard_speed(np.array([3.0, 0.0, 5.0]), np.array([3.25, 0.2, 5.0]), env, 0.1, **_limits(3))
    np.testing.assert_allclose(v, [3.25, 0.0, 4.6])  # the first within the margin
    assert cause.tolist() == [safety.OK, safety.JUNCTION, safety.JUNCTION]


def test_a_stop_line_beyond_the_stopping_gap_never_slows_the_fastest_allowed_speed():
    # the write path asks a junction's foes and signal only within this gap: beyond it, the signal
    # clamp cannot bind, so skipping the query changes no step
    v = np.array([0.0, 0.3, 5.0, 14.0, 30.0])
    decel, tau = np.full(5, 4.5), np.full(5, 1.0)
    gap = safety.stopping_gap(v, decel, tau)
    np.testing.assert_allclose(safety.safe_speed(gap, np.zeros(5), decel, tau), v, atol=1e-9)
    assert (safety.safe_speed(gap + 0.5, np.zeros(5), decel, tau) > v).all()
    env = safety.Surroundings(np.full(5, np.inf), np.zeros(5), gap)
    out, cause = safety.guard_speed(v, v, env, 0.1, **_limits(5))
    np.testing.assert_allclose(out, v)
    assert (cause == safety.OK).all()


def test_braking_never_exceeds_the_emergency_deceleration():
    env = safety.Surroundings(np.array([0.0]), np.array([0.0]), np.array([np.inf]))
    v, cause = safety.guard_speed(np.array([20.0]), np.array([20.0]), env, 0.1, **_limits(1))
    assert v[0] == 20.0 - 9.0 * 0.1 and cause[0] == safety.LEADER


def test_acceleration_and_speed_limits_apply():
    env = safety.Surroundings(np.full(2, np.inf), np.zeros(2), np.full(2, np.inf))
    v, cause = safety.guard_speed(np.array([10.0, 29.9]), np.array([15.0, 40.0]), env, 0.1, **_limits(2))
    np.testing.assert_allclose(v, [10.26, 30.0])
    assert cause.tolist() == [safety.ACCEL, safety.SPEED]


def test_of_several_samples_the_fastest_the_layer_accepts_is_taken_else_the_one_it_changes_least():
    # vehicles (columns): one where the layer accepts samples 0 and 2 (2 is faster), one where it accepts
    # none (sample 1 is changed least), one whose only accepted sample is unusable, one with a tie
    speed = np.array([[3.0, 9.0, 1.0, 5.0],
                      [8.0, 6.0, 2.0, 5.0],
                      [5.0, 7.0, 9.0, 5.0]])  # fmt: skip
    guarded = np.array([[3.0, 4.0, 1.0, 5.0],
                        [4.0, 5.5, 1.5, 5.0],
                        [5.0, 4.0, 2.0, 5.0]])  # fmt: skip
    cause = np.where(guarded == speed, safety.OK, safety.LEADER)
    valid = np.ones((3, 4), bool)
    valid[0, 2] = False
    assert safety.fastest_accepted(speed, guarded, cause, valid).tolist() == [2, 1, 1, 0]


def test_the_layer_starts_a_standing_vehicle_only_where_nothing_ahead_holds_it_and_its_plan_waits():
    # vehicles: free; a standing leader 3 m ahead; a red stop line 2 m ahead; SUMO's driver waits at a
    # junction; already moving; a plan that starts by itself; a 2 m/s speed limit; free and barely
    # rolling, with SUMO's driver going on at the command; a leader 3 m ahead rolling at 1 m/s; one
    # rolling as slowly as the car itself; on a junction's lane at 2 m/s, slowing (`below` 3 m/s there)
    n = 11
    inf = np.full(n, np.inf)
    gap, lead, stop, sumo = inf.copy(), np.zeros(n), inf.copy(), inf.copy()
    gap[1], stop[2], sumo[3], sumo[7] = 3.0, 2.0, 0.0, 0.3
    gap[8], lead[8], gap[9], lead[9] = 3.0, 1.0, 3.0, 0.3
    env = safety.Surroundings(gap, lead, stop, sumo, np.zeros(n, bool), inf.copy())
    speed_now = np.array([0.0, 0.0, 0.0, 0.0, 4.0, 0.0, 0.0, 0.3, 0.0, 0.0, 2.0])
    plan = np.array([0.0, 0.0, 0.0, 0.0, 4.0, 0.2, 0.0, 0.3, 0.0, 0.0, 1.9])  # m/s (a start at 2.6 m/s^2 gains 0.26)
    max_speed = np.full(n, 13.9)
    max_speed[6] = 2.0
    accel = np.full(n, 2.6)
    below = np.full(n, safety.MOVE_OFF_BELOW_MPS)
    below[10] = safety.JUNCTION_CLEAR_MPS
    kick = safety.move_off(speed_now, plan, speed_now + accel * 0.1, env, below, accel=accel, decel=np.full(n, 4.5),
                           tau=np.ones(n), max_speed=max_speed, dt=0.1)  # fmt: skip
    assert kick.tolist() == [True, False, False, False, False, False, False, True, True, False, True]


def test_advance_is_shortened_along_its_direction():
    out, back = safety.clamp_advance(np.array([[0.0, 0.0]]), np.array([[3.0, 4.0]]), np.array([10.0]), 0.1,
                                     np.array([np.arctan2(4.0, 3.0)]))  # fmt: skip
    np.testing.assert_allclose(out, [[0.6, 0.8]])
    assert not back.any()


def test_a_step_backwards_is_dropped():
    out, back = safety.clamp_advance(np.array([[0.0, 0.0]]), np.array([[-1.0, 0.5]]), np.array([10.0]), 0.1,
                                     np.array([0.0]))  # fmt: skip
    assert out[0, 0] == 0.0 and back.tolist() == [True]


def _keep_clear(xy_now, target, xy_rest):
    n, m = len(xy_now), len(xy_rest)
    return safety.keep_clear(np.asarray(xy_now, float), np.asarray(target, float), np.zeros(n), np.array([[5.0, 2.0]] * n),
                             np.asarray(xy_rest, float).reshape(m, 2), np.zeros(m), np.array([[5.0, 2.0]] * m))  # fmt: skip


def test_a_move_that_would_come_within_the_margin_of_a_box_is_halved_then_held():
    # a car 5 m long behind a standing one whose back is at x = 7.5: front at 2.5 now
    out, held = _keep_clear([[0.0, 0.0]], [[1.0, 0.0]], [[10.0, 0.0]])
    assert held.tolist() == [False] and out.tolist() == [[1.0, 0.0]]  # 4.0 m of clearance left
    margin = 2 * safety.BOX_MARGIN_M
    out, held = _keep_clear([[0.0, 0.0]], [[5.0 - margin + 0.2, 0.0]], [[10.0, 0.0]])  # too close: half is fine
    np.testing.assert_allclose(out, [[(5.0 - margin + 0.2) / 2, 0.0]])
    assert held.tolist() == [True]
    out, held = _keep_clear([[4.2, 0.0]], [[4.8, 0.0]], [[10.0, 0.0]])  # even half comes too close: wait
    assert out.tolist() == [[4.2, 0.0]] and held.tolist() == [True]


def test_a_vehicle_held_back_holds_back_its_follower_and_close_neighbours_can_still_part():
    # the leader is held to half its move by a standing car; its follower, which planned to close up on
    # the leader's full move, gives way too (the leader is never held back by its follower)
    out, held = _keep_clear([[4.0, 0.0], [-2.0, 0.0]], [[4.6, 0.0], [-1.0, 0.0]], [[10.0, 0.0]])
    assert held.tolist() == [True, True]
    np.testing.assert_allclose(out[:, 0], [4.3, -1.5])
    # two cars 0.3 m apart side by side (within the margin already) may drive on if they do not touch
    out, held = _keep_clear([[0.0, 0.0]], [[1.0, 0.0]], [[0.0, 2.3]])
    assert held.tolist() == [False]


def test_two_boxes_closer_than_the_keep_gap_may_only_part():
    # 1 cm side by side (SUMO placing cars on curved junction lanes errs by millimetres a step): driving
    # on alongside waits, a move that parts them by at least CLOSE_PART_M goes, and at the keep gap
    # driving on alongside goes again
    side = 2.0 + 0.01
    out, held = _keep_clear([[0.0, 0.0]], [[0.5, 0.0]], [[0.0, side]])
    assert held.tolist() == [True] and out.tolist() == [[0.0, 0.0]]
    out, held = _keep_clear([[0.0, 0.0]], [[0.5, -safety.CLOSE_PART_M - 1e-3]], [[0.0, side]])
    assert held.tolist() == [False]
    out, held = _keep_clear([[0.0, 0.0]], [[0.5, 0.0]], [[0.0, 2.0 + safety.CLOSE_KEEP_M + 1e-3]])
    assert held.tolist() == [False]


def test_holds_travel_back_a_whole_queue_so_no_moved_box_ends_in_another():
    # twelve 5 m cars 0.4 m apart behind a standing one, each planning 1 m: the front one must wait,
    # then the one behind it, and so on; each try settles one car more (a fixed six tries left the
    # back of the queue driving into the cars held in front of it)
    n, pitch = 12, 5.4
    now = np.array([[-pitch * (i + 1), 0.0] for i in range(n)])
    out, held = _keep_clear(now.tolist(), (now + [1.0, 0.0]).tolist(), [[0.0, 0.0]])
    assert held.all()
    boxes = np.concatenate([out, [[0.0, 0.0]]])
    assert len(box_overlaps(boxes, np.zeros(n + 1), np.tile([5.0, 2.0], (n + 1, 1)))) == 0


def test_a_speed_command_is_checked_with_no_sideways_part_and_a_lane_change_on_the_new_lanes_centre():
    # three vehicles 0.4 m left of their lane's centre (3.2 m lanes): a speed command on lane 1, a
    # change from lane 1 to lane 2, and a move on a junction (no hint)
    along, hint, lane = np.array([True, False, True]), np.array([1, 2, -1]), np.array([1, 1, -1])
    placed, shift = safety.sumo_lane_shift(along, hint, lane, np.full(3, 3.2), np.full(3, 0.4))
    assert placed.tolist() == [True, True, False]
    np.testing.assert_allclose(shift[:2], [0.0, 3.2 - 0.4])
    # placed: a plan drifting 0.1 m sideways is checked where SUMO puts it, straight ahead
    at = safety.placed_by_sumo(np.zeros((1, 2)), np.array([[1.0, 0.1]]), np.zeros(1), shift[:1])
    np.testing.assert_allclose(at, [[1.0, 0.0]])


def test_a_lane_change_is_checked_where_sumo_puts_the_car_on_the_new_lane_not_at_the_plans_point():
    # heading north (yaw 90 deg): left is -x. The route needs the lane to the left (3.2 m wide) before
    # the edge ends, so the lane hint is that lane although the plan's step drifts only 0.2 m; a car
    # stands in that lane level with the target, well clear of the plan's own point.
    now, plan, yaw = np.array([[0.0, 0.0]]), np.array([[-0.2, 1.0]]), np.array([np.pi / 2])
    placed = safety.placed_by_sumo(now, plan, yaw, np.array([3.2]))
    np.testing.assert_allclose(placed, [[-3.2, 1.0]], atol=1e-12)  # the new lane's centre, same advance
    size = np.array([[5.0, 1.8]])
    kw = dict(yaw=yaw, size=size, xy_rest=np.array([[-3.2, -3.0]]), yaw_rest=yaw, size_rest=size)
    _, held_plan = safety.keep_clear(now, plan, **kw)
    assert held_plan.tolist() == [False]  # 3.0 m apart side to side at the plan's point
    _, held_placed = safety.keep_clear(now, placed, **kw)
    assert held_placed.tolist() == [True]  # on the new lane its back would overlap the neighbour's front
    # the change is called off and the move made in full on the car's own lane (its centre: 0.0 m over)
    out, held, off = safety.keep_clear_placed(now, plan, placed=np.array([True]), lane_shift=np.array([3.2]),
                                              own_shift=np.array([0.0]), changing=np.array([True]), **kw)  # fmt: skip
    assert off.tolist() == [True] and held.tolist() == [False]
    np.testing.assert_allclose(out, [[0.0, 1.0]], atol=1e-12)
    # a move that is not a lane change is never called off, only shortened
    out, held, off = safety.keep_clear_placed(now, placed, placed=np.array([False]), lane_shift=np.array([0.0]),
                                              own_shift=np.array([0.0]), changing=np.array([False]), **kw)  # fmt: skip
    assert off.tolist() == [False] and held.tolist() == [True]


def test_a_lane_change_into_a_standing_car_is_called_off_even_when_the_changer_is_a_centimetre_ahead():
    """The one-hour soak's collision (t = 2455.2 s): two moved cars level with each other, heading
    north; vehicle 773 stands in the left lane, vehicle 571 must change into it (its route turns left)
    and has crept 1 cm past 773. The rule "the one the other is more in front of gives way" picked the
    standing 773, whose hold changes nothing, so the change went through into it. A vehicle held in
    full already cannot give way: the other one does, and the change is called off."""
    yaw = np.full(2, np.pi / 2)
    now = np.array([[101.6, 261.11], [104.8, 261.12]])  # [773, 571] box centres
    plan = np.array([[101.6, 261.11], [104.8, 261.16]])  # 773 stands; 571 creeps on
    size = np.array([[5.0, 1.8], [5.0, 1.8]])
    out, held, off = safety.keep_clear_placed(
        now, plan, yaw, size, np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)),
        placed=np.array([False, True]), lane_shift=np.array([0.0, 3.2]), own_shift=np.array([0.0, 0.0]),
        changing=np.array([False, True]),
    )  # fmt: skip
    assert off.tolist() == [False, True]  # 571's change is called off ...
    np.testing.assert_allclose(out[1], [104.8, 261.16], atol=1e-9)  # ... and it moves on its own lane
    np.testing.assert_allclose(out[0], now[0], atol=1e-12)


def _frames(cfg, tmp_path, steps: int):
    """SUMO alone on `cfg` for `steps` steps: (api, observer, actuator, frame) after each."""
    from bridge.actuate import Actuator
    from bridge.network import load_map
    from bridge.observe import Observer
    from bridge.scenario import load_scenario
    from bridge.session import SessionOptions, SumoSession

    scenario = load_scenario(cfg)
    map_ = load_map(scenario.net_file, cache_dir=tmp_path)
    with SumoSession(SessionOptions(config=scenario.config, out_dir=None)) as sim:
        obs = Observer(sim.api, map_, 11, 0.1)
        act = Actuator(sim.api)
        for _ in range(steps):
            sim.step()
            yield sim.api, obs, act, obs.read()


def test_signal_at_lane_end_from_the_frame_agrees_with_sumos_next_tls(grid_cfg, tmp_path):
    """The safety layer reads the signal at a lane's end from the frame's state strings instead of
    asking getNextTLS per vehicle; over 300 steps of the grid, both give the same state and distance."""
    checked = 0
    for api, obs, act, frame in _frames(grid_cfg, tmp_path, 300):
        for vid in frame.ids:
            lane, route, ri = api.vehicle.getLaneID(vid), api.vehicle.getRoute(vid), api.vehicle.getRouteIndex(vid)
            info = act.lane_info(lane)
            if info is None or info.internal or ri + 1 >= len(route):
                continue
            c = obs.signals.link_char.get((lane, route[ri + 1]))
            if c is None:
                continue
            tls = api.vehicle.getNextTLS(vid)
            assert tls, vid
            assert tls[0][3] == frame.signal_chars[c]
            assert tls[0][2] == pytest.approx(info.length - api.vehicle.getLanePosition(vid), abs=1e-6)
            checked += 1
    assert checked > 1000


def test_the_next_stop_line_past_an_unsignalled_lane_end_is_never_nearer_than_the_next_edges_shortest_lane(tmp_path):
    """Where the link at a lane's end has no signal, or the vehicle is on a junction, the loop leaves out
    SUMO's `getNextTLS` when the rest of the lane plus the next route edge's shortest lane already
    reaches beyond any stop line that could slow the vehicle. Over 300 steps of a busy grid (signals
    inside, none at its rim), that bound (with the located route index) is never more than SUMO's
    distance to the next light."""
    from bridge.bench import BenchCase, build_scenario
    from bridge.loop import Loop

    checked = {"junction": 0, "unsignalled": 0}
    for api, obs, act, frame in _frames(build_scenario(BenchCase(300, grid=6), cache=tmp_path), tmp_path, 300):
        ids = list(frame.ids)
        loc = act.locate(ids, Loop._traci_errors())
        for j, vid in enumerate(ids):
            info, route, ri = loc.lane(j), api.vehicle.getRoute(vid), int(loc.route_index[j])
            if info is None or ri + 1 >= len(route):
                continue
            if not info.internal and f"{info.edge}_{info.index}" in obs.signals.signalled_lanes:
                continue
            tls = api.vehicle.getNextTLS(vid)
            if not tls:
                continue
            bound = loc.to_end[j] + act.edge_length(route[ri + 1])
            assert bound <= tls[0][2] + 1e-9, (vid, info, route[ri + 1], bound, tls[0])
            checked["junction" if info.internal else "unsignalled"] += 1
    assert checked["junction"] > 1000 and checked["unsignalled"] > 100, checked


def test_every_junction_foe_of_a_vehicle_at_a_red_stop_line_lies_beyond_the_stop_line(tmp_path):
    """`read_surroundings` leaves out SUMO's `getJunctionFoes` for a vehicle whose lane ends at a red
    signal on its route: the red stop line binds first. Over 300 steps of a busy grid, every foe of
    such a vehicle has its conflict point at or beyond the end of the vehicle's lane."""
    from bridge.bench import BenchCase, build_scenario
    from bridge.loop import Loop

    checked = 0
    for api, obs, act, frame in _frames(build_scenario(BenchCase(300, grid=6), cache=tmp_path), tmp_path, 300):
        ids = list(frame.ids)
        loc = act.locate(ids, Loop._traci_errors())
        for j, vid in enumerate(ids):
            info, route, ri = loc.lane(j), api.vehicle.getRoute(vid), int(loc.route_index[j])
            if info is None or info.internal or ri + 1 >= len(route):
                continue
            c = obs.signals.link_char.get((f"{info.edge}_{info.index}", route[ri + 1]))
            if c is None or frame.signal_chars[c] not in safety.RED:
                continue
            for foe in api.vehicle.getJunctionFoes(vid, safety.JUNCTION_LOOKAHEAD_M):
                assert foe[1] >= loc.to_end[j] - 1e-9, (vid, info, foe)
                checked += 1
    assert checked > 1000, checked


def test_the_short_leader_search_finds_every_binding_leader_or_leaves_it_to_sumos_junction_speed(tmp_path):
    """`read_surroundings` asks SUMO for a leader only as far as one could slow the vehicle (a shorter
    search is cheaper). Over 200 steps of a busy grid driven by the model, wherever SUMO's search over
    max(30 m, 6 s) finds a leader near enough to bind, the short search reports the same leader at the
    same gap (including leaders whose back is still on the vehicle's lane while their front is on the
    junction), or the leader is a junction foe with no part of it on the vehicle's lane, which SUMO's
    search reports with a gap shorter than its distance: then it is among the vehicle's junction foes
    and SUMO's own driver's speed, which weighs it, was read for the vehicle (the junction clamp of
    `guard_speed`)."""
    from bridge.actuate import Actuator
    from bridge.bench import BenchCase, build_scenario
    from bridge.config import RunConfig
    from bridge.loop import Loop

    scenario = build_scenario(BenchCase(300, grid=6), cache=tmp_path)  # 300 vehicles inserted at once
    seen = {"binding": 0, "same": 0, "beyond_lane": 0, "junction_foe": 0}

    def check(k, obs, frame, learned):
        api, t, slot, ids = obs.api, obs.table, frame.slot, list(frame.ids)
        if not ids:
            return np.zeros(0, dtype=bool)
        loc = Actuator(api).locate(ids, Loop._traci_errors())
        top = np.minimum(t.max_speed[slot], frame.speed + t.accel[slot] * 0.1)
        env = safety.read_surroundings(api.vehicle, ids, frame.speed_of, frame.speed, t.decel[slot],
                                       loc.to_end, top, t.tau[slot], min_gap=t.min_gap[slot],
                                       longest=float(t.length[slot].max()))  # fmt: skip
        bind = safety.stopping_gap(top + safety.TOLERANCE_MPS, t.decel[slot], t.tau[slot])
        for i, vid in enumerate(ids):
            far = api.vehicle.getLeader(vid, max(30.0, 6.0 * float(frame.speed[i])))
            if not (far and far[0] and far[1] < bind[i]):
                continue
            seen["binding"] += 1
            leader_lane = api.vehicle.getLaneID(far[0])
            if env.leader_gap[i] == far[1]:
                assert env.leader_speed[i] == api.vehicle.getSpeed(far[0])
                seen["same"] += 1
                seen["beyond_lane"] += leader_lane != api.vehicle.getLaneID(vid)
            else:  # missed: only a foe on the junction with no part of it on this vehicle's lane (wholly on
                # the junction, or coming from another approach; measured: a car 0.6 m short of wholly on
                # the junction from the crossing road, reported at 0.24 m while 15 m ahead)
                whole = api.vehicle.getLanePosition(far[0]) >= api.vehicle.getLength(far[0])
                came_from = api.vehicle.getRoute(far[0])[api.vehicle.getRouteIndex(far[0])]
                foes = {f[0] for f in api.vehicle.getJunctionFoes(vid, safety.JUNCTION_LOOKAHEAD_M)}
                assert leader_lane.startswith(":") and (whole or came_from != api.vehicle.getRoadID(vid)), (k, vid, far)
                assert far[0] in foes and np.isfinite(env.sumo_speed[i]), (k, vid, far, leader_lane)
                seen["junction_foe"] += 1
        return np.zeros(frame.num_vehicles, dtype=bool)

    cfg = RunConfig(scenario=str(scenario), steps=200, replan_every=5, out=str(tmp_path / "run"), fcd=False,
                    progress=False, monitor=False, threads=1)  # fmt: skip
    Loop(cfg, tap=check).run()
    assert seen["binding"] > 1000 and seen["beyond_lane"] > 10 and seen["same"] > 0.95 * seen["binding"], seen


def test_free_ahead_is_the_gap_to_the_nearest_back_ahead_on_the_same_lane_only():
    lane = np.array([2, 1, 2, 2, 1, 0, 3, 3])
    pos = np.array([10.0, 5.0, 30.0, 50.0, 40.0, 7.0, 12.0, 12.0])
    length = np.array([5.0, 5.0, 5.0, 30.0, 5.0, 5.0, 5.0, 5.0])
    free, mate = safety.free_ahead(lane, pos, length)
    # lane 2: the long vehicle at 50 m reaches back to 20 m, over the one at 30 m: both behind it count it
    assert free[:5].tolist() == [10.0, 30.0, -10.0, np.inf, np.inf]
    assert free[5] == -np.inf  # off lane
    assert free[6:].tolist() == [-np.inf, -np.inf]  # level with each other: SUMO's order decides
    # the next one along the lane is the leader where its back is the nearest: not for the first on lane 2,
    # whose nearest back is the long vehicle's, beyond the next one (they overlap)
    assert mate.tolist() == [-1, 4, 3, -1, -1, -1, -1, -1]


@pytest.mark.parametrize("lanes, vehicles", [(1, 120), (6, 40), (40, 300), (3, 0)])
def test_free_ahead_equals_a_search_over_every_pair_on_the_same_lane(lanes, vehicles):
    """Random scenes, with level vehicles and (one lane, 120 vehicles) a lane whose vehicles are sorted by
    the merge sort rather than by insertion: each gap is the brute force's to the bit."""
    g = np.random.default_rng(lanes * 1000 + vehicles)
    lane = g.integers(0, lanes + 1, vehicles)
    pos = np.round(g.uniform(0.0, 200.0, vehicles), 1)  # (one decimal: some vehicles level)
    length = g.choice([4.5, 12.0], vehicles)
    want, want_mate = np.full(vehicles, np.inf), np.full(vehicles, -1)
    level = [lane[a] != 0 and any(b != a and lane[b] == lane[a] and pos[b] == pos[a] for b in range(vehicles))
             for a in range(vehicles)]  # fmt: skip
    for a in range(vehicles):
        mates = [b for b in range(vehicles) if b != a and lane[b] == lane[a] and pos[b] >= pos[a]]
        if lane[a] == 0 or level[a]:
            want[a] = -np.inf
        elif mates:
            want[a] = min(pos[b] - length[b] for b in mates) - pos[a]
            nxt = min(mates, key=lambda b: pos[b])  # the next one along the lane: its leader, if level with none
            if not level[nxt] and all(pos[nxt] - length[nxt] < pos[b] - length[b] for b in mates if b != nxt):
                want_mate[a] = nxt
    got, mate = safety.free_ahead(lane, pos, length)
    assert got.tobytes() == want.tobytes()
    assert mate.tolist() == want_mate.tolist()
    assert vehicles == 0 or (np.isfinite(got).any() and (mate >= 0).any())


def _ends_of_one_junction():
    """Lane rows: 1 a 50 m lane into junction J (its internal lanes: rows 3 and 4), 2 a 100 m lane out of it
    (from row 1 through row 3), 5 a 100 m lane out of it too, the way of row 4 (from a lane not shown)."""
    from bridge.crossing import LaneEnds

    ids = ["", "a_0", "b_0", ":J_0_0", ":J_1_0", "c_0"]
    links = {"a_0": (("b_0", ":J_0_0"),), "b_0": (), "c_0": (), ":J_0_0": (("b_0", ""),), ":J_1_0": (("c_0", ""),)}
    ends = LaneEnds.of(ids, links.__getitem__, lambda edge: "J" if edge in ("b", "c") else "I")
    return ends, np.array([0.0, 50.0, 100.0, 0.0, 0.0, 100.0])


def test_free_past_end_carries_a_free_way_over_an_empty_junction_onto_the_lane_after_it():
    """A car 10 m before its lane's end, with no vehicle on the junction and the next one's back 40 m into
    the lane after it, is free 10 + 40 m on; 12 m long vehicles, the longest, could reach back no further."""
    ends, lane_length = _ends_of_one_junction()
    j = ends.end_junction[1]  # J's number
    assert ends.junction.tolist() == [-1, -1, -1, j, j, -1] and ends.end_junction[[2, 5]].tolist() == [-1, -1]
    assert ends.from_junction[[2, 5]].tolist() == [j, j] and ends.from_junction[1] not in (-1, j)

    def free(lane, pos, length, mate_free=np.inf):
        f = np.full(len(lane), np.inf)
        f[0] = mate_free
        return safety.free_past_end(f, np.array(lane), np.array(pos), np.array(length), lane_length, 12.0, ends)[0]

    assert free([1, 2], [40.0, 45.0], [5.0, 5.0]) == 10.0 + 40.0  # the back of the car ahead
    assert free([1, 2], [40.0, 99.0], [5.0, 5.0]) == 10.0 + (100.0 - 12.0)  # far on: less 12 m
    assert free([1], [40.0], [5.0]) == 10.0 + 88.0  # nothing on
    # where a vehicle is on the junction, has its back on it, or the car has a lane-mate: as it was
    assert free([1, 4], [40.0, 1.0], [5.0, 5.0]) == np.inf  # on a junction lane (another way's)
    assert free([1, 5], [40.0, 3.0], [5.0, 5.0]) == np.inf  # its back still on the junction
    assert free([1, 2], [40.0, 3.0], [5.0, 5.0]) == np.inf  # (the same, on the car's own way)
    assert free([1, 1], [40.0, 45.0], [5.0, 5.0], mate_free=0.0) == 0.0  # a lane-mate ahead
    # on the junction, the only vehicle there: on to the lane its way ends on (the junction's lane as 0 m)
    assert ends.count[[3, 4]].tolist() == [1, 1] and ends.flat[ends.first[[3, 4]]].tolist() == [2, 5]
    assert free([3, 2], [2.0, 45.0], [5.0, 5.0]) == 40.0
    assert free([3], [2.0], [5.0]) == 100.0 - 12.0
    assert free([3, 4], [2.0, 1.0], [5.0, 5.0]) == np.inf  # another vehicle on the junction
    assert free([3, 5], [2.0, 3.0], [5.0, 5.0]) == np.inf  # another's back still on it


def test_a_leader_search_left_out_for_lane_mates_or_a_clear_way_on_never_misses_a_leader_that_binds_nor_changes_its_gap(
    tmp_path,
):
    """`read_surroundings` does not ask SUMO for the leader of a vehicle whose lane-mates ahead are all
    too far to bind, or that has none and is far from its lane's end, nor of one whose next vehicle along
    the lane `free_ahead` knows (its `mate`), nor of one whose way past its lane's end `free_past_end`
    knows clear for longer than could bind. Over 200 steps of a busy grid driven by the model, with the
    safety layer, the leaders it reads that way bind exactly where those of a search for every vehicle
    do, at the same gap and speed; every mate is SUMO's leader, at its gap to the bit; every leader SUMO
    finds past a lane's end lies at least as far as `free_past_end` says; most searches are left out, and
    `free_past_end` leaves out more."""
    from bridge.actuate import Actuator
    from bridge.bench import BenchCase, build_scenario
    from bridge.config import RunConfig
    from bridge.loop import Loop

    scenario = build_scenario(BenchCase(300, grid=6), cache=tmp_path)  # 300 vehicles inserted at once
    seen = {"vehicles": 0, "binding": 0, "left_out": 0, "mates": 0, "past_end": 0, "past_end_found": 0,
            "left_out_past_end": 0, "left_out_standing": 0}  # fmt: skip
    held = {}

    def check(k, obs, frame, learned):
        api, t, slot, ids = obs.api, obs.table, frame.slot, list(frame.ids)
        if not ids:
            return np.zeros(0, dtype=bool)
        act = held.setdefault("act", Actuator(api, lateral=False))
        loc = act.locate(ids, Loop._traci_errors())
        on = np.flatnonzero(loc.on_lane)
        ids, slot = [ids[i] for i in on.tolist()], slot[on]
        speed = frame.speed[on]
        top = np.minimum(t.max_speed[slot], speed + t.accel[slot] * 0.1)
        length = t.length[frame.slot]
        free_all, mate = safety.free_ahead(loc.lane_row, loc.pos, length)
        ends = act.lane_ends()
        past = safety.free_past_end(free_all, loc.lane_row, loc.pos, length, act.lane_columns()[3],
                                    float(length.max()), ends)[on]  # fmt: skip
        free, mate = free_all[on], mate[on]
        known = mate >= 0
        mate_gap, mate_speed = np.full(len(on), np.nan), np.zeros(len(on))
        m = mate[known]
        mate_gap[known] = loc.pos[m] - t.length[frame.slot[m]] - loc.pos[on[known]] - t.min_gap[slot[known]]
        mate_speed[known] = frame.speed[m]
        args = (api.vehicle, ids, frame.speed_of, speed, t.decel[slot], loc.to_end[on], top, t.tau[slot])
        kw = dict(min_gap=t.min_gap[slot], longest=float(length.max()))
        every = safety.read_surroundings(*args, **kw)
        short = safety.read_surroundings(*args, **kw, free_ahead=free, mate_gap=mate_gap, mate_speed=mate_speed)
        shorter = safety.read_surroundings(*args, **kw, free_ahead=past, mate_gap=mate_gap,
                                           mate_speed=mate_speed)  # fmt: skip
        # the next vehicle along the lane is SUMO's leader, at SUMO's gap to the bit (the search asks every one)
        np.testing.assert_array_equal(every.leader_gap[known], mate_gap[known])
        np.testing.assert_array_equal(every.leader_speed[known], mate_speed[known])
        seen["mates"] += int(known.sum())
        # past the lane's end SUMO finds no vehicle nearer than `free_past_end` says (less the minGap its
        # gaps leave out)
        extended = np.flatnonzero(past != free)
        assert np.isinf(free[extended]).all() and np.isfinite(past[extended]).all()
        found = extended[np.isfinite(every.leader_gap[extended])]
        assert (every.leader_gap[found] >= past[found] - t.min_gap[slot[found]] - 1e-9).all()
        seen["past_end"] += len(extended)
        seen["past_end_found"] += len(found)
        bind = safety.stopping_gap(top + safety.TOLERANCE_MPS, t.decel[slot], t.tau[slot])
        binding = every.leader_gap <= bind
        # a standing vehicle whose leader is left out could go behind the one SUMO finds (`move_off`)
        standing = speed < safety.MOVE_OFF_BELOW_MPS
        behind = safety.safe_speed(every.leader_gap, every.leader_speed, t.decel[slot], t.tau[slot])
        for got in (short, shorter):
            np.testing.assert_array_equal(got.leader_gap <= bind, binding)
            np.testing.assert_array_equal(got.leader_gap[binding], every.leader_gap[binding])
            np.testing.assert_array_equal(got.leader_speed[binding], every.leader_speed[binding])
            left_out = standing & np.isinf(got.leader_gap) & np.isfinite(every.leader_gap)
            assert (behind[left_out] >= safety.MOVE_OFF_FREE_MPS).all()
        seen["left_out_standing"] += int((standing & np.isinf(shorter.leader_gap) & np.isfinite(every.leader_gap)).sum())
        seen["vehicles"] += len(ids)
        seen["binding"] += int(binding.sum())
        seen["left_out"] += int((np.isinf(short.leader_gap) & np.isfinite(every.leader_gap)).sum())
        seen["left_out_past_end"] += int((np.isinf(shorter.leader_gap) & np.isfinite(short.leader_gap)).sum())
        return np.zeros(frame.num_vehicles, dtype=bool)

    cfg = RunConfig(scenario=str(scenario), steps=200, replan_every=5, out=str(tmp_path / "run"), fcd=False,
                    progress=False, monitor=False, threads=1)  # fmt: skip
    Loop(cfg, tap=check).run()
    assert seen["binding"] > 1000 and seen["left_out"] > 1000 and seen["mates"] > 1000, seen
    assert seen["past_end"] > 1000 and seen["past_end_found"] > 100 and seen["left_out_past_end"] > 100, seen
    assert seen["left_out_standing"] > 100, seen


def _eager(top_mps: float):
    """A policy that always speeds up at 2 m/s^2 along its heading, to `top_mps` (or its speed now)."""
    import torch

    from bridge.policies import ConstantVelocityPolicy, Plan

    class Eager(ConstantVelocityPolicy):
        def plan(self, scene, seed):
            rows = torch.nonzero(scene.predicted).flatten().numpy()
            now = scene.agent_state[rows, -1].double().numpy()  # [A_p, 4]
            t = np.arange(1, self.horizon + 1) * scene.dt  # [T] s
            speed = np.minimum(now[:, 3, None] + 2.0 * t, np.maximum(now[:, 3, None], top_mps))  # [A_p, T]
            dist = np.cumsum(speed * scene.dt, axis=1)  # [A_p, T] m
            heading = np.stack([np.cos(now[:, 2]), np.sin(now[:, 2])], -1)
            xy = now[:, None, :2] + dist[..., None] * heading[:, None]
            return Plan(rows, xy, np.repeat(now[:, 2:3], self.horizon, 1), speed, np.isfinite(xy).all(-1))

    return Eager()


def test_the_allowed_speed_is_the_lanes_limit_and_brakes_ahead_of_a_slower_next_edge():
    limit, nxt = np.array([13.89, 13.89, np.inf, 13.89]), np.array([np.inf, 8.33, 8.33, 8.33])
    to_end, decel, factor = np.array([50.0, 100.0, 0.0, 0.0]), np.full(4, 4.5), np.array([1.0, 1.0, 1.0, 1.1])
    got = safety.allowed_speed(limit, nxt, to_end, decel, factor)
    np.testing.assert_allclose(got, [13.89, 13.89, 8.33, 8.33 * 1.1])
    far_enough = (13.89**2 - 8.33**2) / (2 * 4.5)  # m: from here on the next edge's limit binds
    np.testing.assert_allclose(safety.allowed_speed(limit[:1], nxt[1:2], np.array([far_enough / 2]), decel[:1], factor[:1]),
                               [np.sqrt(8.33**2 + 4.5 * far_enough)])  # fmt: skip


def test_learned_cars_keep_to_the_speed_limit_times_their_speed_factor(tmp_path):
    """A policy that wants 30 m/s on the arterial (13.89 m/s lanes): over 600 steps no learned car on a
    normal lane drives faster than its lane's limit times its speed factor (SUMO's drivers' rule), but
    for the guard's tolerance."""
    from bridge.config import RunConfig
    from bridge.loop import Loop
    from tests.conftest import NETWORKS

    seen = {"checked": 0, "at_limit": 0}

    def watch(k, obs, frame, learned):
        v = obs.api.vehicle
        for j, vid in enumerate(frame.ids):
            lane = v.getLaneID(vid)
            if lane.startswith(":") or k < 2:
                continue
            cap = obs.api.lane.getMaxSpeed(lane) * v.getSpeedFactor(vid)
            assert frame.speed[j] <= cap + safety.TOLERANCE_MPS + 1e-6, (k, vid, lane, frame.speed[j], cap)
            seen["checked"] += 1
            seen["at_limit"] += frame.speed[j] > cap - 0.1
        return np.zeros(frame.num_vehicles, dtype=bool)

    cfg = RunConfig(scenario=str(NETWORKS / "arterial" / "arterial.sumocfg"), policy="cv", steps=600,
                    out=str(tmp_path / "run"), fcd=False, progress=False, monitor=False, threads=1)  # fmt: skip
    Loop(cfg, policy=_eager(30.0), tap=watch).run()
    assert seen["checked"] > 5000 and seen["at_limit"] > 1000, seen


def _standing_at_red(api, frame) -> str | None:
    """A vehicle SUMO's driver has brought to a halt at a red light, with no leader (None: none yet)."""
    for j, vid in enumerate(frame.ids):
        tls = api.vehicle.getNextTLS(vid)
        if frame.speed[j] < 0.01 and tls and tls[0][2] < 3.0 and tls[0][3] in safety.RED and not api.vehicle.getLeader(vid, 50.0):
            return vid
    return None


def test_sumos_junction_speed_is_capped_by_the_last_command_so_a_held_car_asks_its_link_whether_to_go(grid_cfg, tmp_path):
    """`getSpeedWithoutTraCI` is SUMO's driver computed with the last `setSpeed` as its top speed: a car
    held at 0 at a red light reads 0 through the green that follows, with no leader and no foe. Told
    the command, `read_surroundings` marks it held, and for a plan that moves it off `let_go` asks
    SUMO's link at the lane's end instead: closed at red (the car stays held at SUMO's 0), open at
    green (no junction limit). Told the light, it asks no link at red and answers the same."""
    from bridge.loop import Loop

    vid, held, seen = None, 0, {"red": 0, "green": 0}
    for api, obs, act, frame in _frames(grid_cfg, tmp_path, 1200):
        if vid is None:
            vid = _standing_at_red(api, frame)
            if vid is not None:
                act.take(vid)
            continue
        act.advance_all([vid], np.zeros(1), Loop._traci_errors())  # held where it stands
        held += 1
        if held < 3:  # (SUMO's answer read at a step is its driver's of the step before)
            continue
        j = frame.ids.index(vid)
        loc = act.locate([vid], Loop._traci_errors())
        t, slot = obs.table, frame.slot[[j]]
        args = (api.vehicle, [vid], frame.speed_of, frame.speed[[j]], t.decel[slot], loc.to_end, t.max_speed[slot], t.tau[slot])
        kw = dict(min_gap=t.min_gap[slot], longest=float(t.length[frame.slot].max()))
        raw = safety.read_surroundings(*args, **kw).sumo_speed[0]
        env = safety.read_surroundings(*args, **kw, commanded=act.commanded([vid]), dawdle=np.zeros(1))
        assert env.held.tolist() == [True]
        safety.let_go(api.vehicle, [vid], env, np.array([0.0]))  # a plan to stand: nothing asked, held
        assert env.sumo_speed[0] == 0.0
        safety.let_go(api.vehicle, [vid], env, np.array([0.26]))  # a plan to move off: its link answers
        told = env.sumo_speed[0]
        state = api.vehicle.getNextTLS(vid)[0][3]
        # told the light at the lane's end, `let_go` asks no link at red, and answers as the link does
        again = safety.read_surroundings(*args, **kw, commanded=act.commanded([vid]), dawdle=np.zeros(1))
        safety.let_go(api.vehicle, [vid], again, np.array([0.26]), lambda r, s=state: [s] * len(r))
        assert again.sumo_speed[0] == told, (frame.time_s, state)
        assert raw == 0.0, (frame.time_s, state, raw)  # SUMO's driver: our 0 back, whatever the light
        if state in safety.RED:
            assert told == 0.0
            seen["red"] += 1
        elif state == "G":
            assert told == np.inf
            seen["green"] += 1
            if seen["green"] >= 50:
                break
    assert vid is not None and seen["red"] > 10 and seen["green"] >= 50, (vid, seen)


def test_a_car_held_on_a_junction_lane_is_let_go_whatever_the_light_of_the_next_junction(grid_cfg, tmp_path):
    """`getNextLinks` lists only the links from normal lanes: for a car on a junction's internal lane its
    first link is the next junction's. So a car the layer held standing inside a junction was let go only
    when that junction's light, a whole edge ahead, showed green. Told which vehicles are on a junction
    lane, `let_go` lets them go without asking: here a car held on one of the grid's junction lanes while
    the next junction's link on its route is red (SUMO's answer to the old question: closed)."""
    from bridge.crossing import junction_of
    from bridge.loop import Loop

    vid, held, checked = None, 0, 0
    for api, obs, act, frame in _frames(grid_cfg, tmp_path, 900):
        if vid is None:
            for v in frame.ids:
                lane = api.vehicle.getLaneID(v)
                entering = api.vehicle.getLanePosition(v) < 2.0
                if lane.startswith(":") and not act.crossings.after_wait(lane) and entering:
                    links = api.vehicle.getNextLinks(v)
                    if links and links[0][5] in safety.RED:
                        vid = v
                        act.take(vid)
                        break
            continue
        if vid not in frame.ids:
            break
        act.advance_all([vid], np.zeros(1), Loop._traci_errors())  # held where it stands
        held += 1
        loc = act.locate([vid], Loop._traci_errors())
        links = api.vehicle.getNextLinks(vid)
        if not loc.internal[0] or not links or links[0][5] not in safety.RED:
            break  # (off the junction, or the next light turned)
        j = frame.ids.index(vid)
        t, slot = obs.table, frame.slot[[j]]
        args = (api.vehicle, [vid], frame.speed_of, frame.speed[[j]], t.decel[slot], loc.to_end, t.max_speed[slot],
                t.tau[slot])  # fmt: skip
        kw = dict(min_gap=t.min_gap[slot], longest=float(t.length[frame.slot].max()))
        env = safety.read_surroundings(*args, **kw, commanded=act.commanded([vid]), dawdle=np.zeros(1))
        if held < 3:
            continue  # (SUMO's answer read at a step is its driver's of the step before)
        assert env.held[0] and env.sumo_speed[0] == 0.0
        # the first link SUMO lists lies past the next junction, not at the end of the car's junction lane
        assert junction_of(links[0][4]) != junction_of(loc.lane(0).edge + "_0"), links[0]
        safety.let_go(api.vehicle, [vid], env, np.array([0.26]))  # asked: the next junction's red answers
        assert env.sumo_speed[0] < safety.MOVING_MPS
        safety.let_go(api.vehicle, [vid], env, np.array([0.26]), on_junction=np.array([True]))
        assert env.sumo_speed[0] == np.inf
        checked += 1
    assert vid is not None and checked >= 3, (vid, checked)


def test_learned_cars_that_stop_near_a_junction_drive_on_once_it_lets_them(grid_cfg, tmp_path):
    """With the safety layer on, cars driven by a policy that always wants to speed up (to 12 m/s at
    2 m/s^2) stop where the layer makes them (red lights, leaders, foes) and drive on again: over 1,000
    steps of the grid, at least 80 % of those that stood for 1 s or more within 30 m of their lane's
    end later drive at 5 m/s or more (SUMO's own drivers on this grid: 54 of 61). Before the layer
    asked SUMO's link, none did: SUMO's junction speed echoed their own 0.

    The plan's next step is followed (`track_s=0`): following its first second changes when cars meet
    at the junctions, and 5 of them then end the run standing in two junctions, each held by a box
    (the move would touch another car's box) or yielding to a car in the conflict area that is itself
    held (27 of 41 drive on). That lock is the layer's, not `let_go`'s, which this test is about."""
    from bridge.config import RunConfig
    from bridge.loop import Loop

    stood: dict[str, int] = {}  # vehicle -> steps standing near its lane's end in a row (at least)
    stopped, drove_on = set(), set()

    def watch(k, obs, frame, learned):
        lanes = [obs.api.vehicle.getLaneID(v) for v in frame.ids]
        for j, vid in enumerate(frame.ids):
            to_end = obs.api.lane.getLength(lanes[j]) - obs.api.vehicle.getLanePosition(vid)
            if frame.speed[j] < 0.1 and to_end < 30.0:
                stood[vid] = stood.get(vid, 0) + 1
                if stood[vid] >= 10:
                    stopped.add(vid)
            else:
                stood[vid] = 0
                if vid in stopped and frame.speed[j] >= 5.0:
                    drove_on.add(vid)
        return np.zeros(frame.num_vehicles, dtype=bool)

    cfg = RunConfig(scenario=str(grid_cfg), policy="cv", steps=1000, out=str(tmp_path / "run"), fcd=False,
                    progress=False, monitor=False, threads=1, track_s=0.0)  # fmt: skip
    summary = Loop(cfg, policy=_eager(12.0), tap=watch).run()
    assert summary["events"]["collisions"] == 0 and summary["events"]["teleports"] == 0, summary["events"]
    assert len(stopped) >= 20 and len(drove_on) >= 0.8 * len(stopped), (len(stopped), len(drove_on))


def test_a_learned_car_on_a_side_street_yields_to_the_main_road_where_its_minor_link_is_closed(tmp_path):
    """The arterial's junction J3 gives the main road priority. A car on the side street S3 driven at a
    constant 13 m/s (never braking by itself) meets a SUMO car on the main road at about the same time.
    Under speed mode 0 SUMO's driver for the learned car ignores right of way and `getJunctionFoes`
    reports no foe: before the minor-link check one of these arrivals ended in a collision on the
    junction (main road car 168 m along its edge at the start). Now the learned car stops while its
    link is closed, and no arrival collides."""
    import libsumo

    from bridge.config import RunConfig
    from bridge.loop import Loop
    from tests.conftest import NETWORKS

    net = NETWORKS / "arterial" / "arterial.net.xml"
    yielded = 0
    for main_pos in (159, 165, 168, 171, 177):
        case = tmp_path / str(main_pos)
        case.mkdir()
        (case / "prio.rou.xml").write_text(
            '<routes>\n  <route id="side" edges="S3_J3 J3_J2"/>\n  <route id="main" edges="J2_J3 J3_J4"/>\n'
            '  <vehicle id="side" route="side" depart="0" departPos="79.6" departSpeed="13" departLane="0"/>\n'
            f'  <vehicle id="main" route="main" depart="0" departPos="{main_pos}" departSpeed="13" departLane="0"/>\n'
            "</routes>\n"
        )
        (case / "prio.sumocfg").write_text(
            f'<configuration>\n  <input><net-file value="{net}"/><route-files value="prio.rou.xml"/></input>\n'
            '  <time><begin value="0"/><step-length value="0.1"/></time>\n</configuration>\n'
        )
        cfg = RunConfig(scenario=str(case / "prio.sumocfg"), policy="cv", learned="ids:^side$", steps=150,
                        out=str(case / "out"), fcd=False, progress=False)  # fmt: skip
        edges = set()
        summary = Loop(cfg, on_step=lambda k, st, seen=edges: seen.add(libsumo.vehicle.getRoadID("side"))).run()
        assert summary["events"]["collisions"] == 0, (main_pos, summary["events"])
        yielded += summary["events"]["interventions"].get("junction_priority", 0) > 0
        assert "J3_J2" in edges, (main_pos, edges)  # it went on once the main road was clear
    assert yielded >= 3


def _dense_boxes(seed: int, count: int) -> tuple[np.random.Generator, np.ndarray, np.ndarray, np.ndarray]:
    """A dense random scene of `count` cars and trucks on 60 x 60 m: the generator (to draw moves with), the box
    centres [count, 2], headings [count] and sizes [count, 2] (length, width)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, 60.0, (count, 2))
    yaw = rng.uniform(-np.pi, np.pi, count)
    size = np.column_stack([rng.uniform(4.0, 12.0, count), rng.uniform(1.7, 2.6, count)])
    return rng, xy, yaw, size


def test_box_pairs_found_for_longer_moves_give_every_move_the_same_answer():
    # a dense random scene (60 moved cars among 40 standing ones): the pairs found for moves up to three
    # times as long as the real ones (keep_clear_placed finds one set for both of its checks) hold
    # the same conflicts, so the check gives the same targets and holds as with its own pairs
    n, m = 60, 40
    rng, xy, yaw, size = _dense_boxes(3, n + m)
    target = xy[:n] + rng.normal(0.0, 1.5, (n, 2))
    kw = dict(yaw=yaw[:n], size=size[:n], xy_rest=xy[n:], yaw_rest=yaw[n:], size_rest=size[n:])
    own, own_held = safety.keep_clear(xy[:n], target, **kw)
    assert 0 < own_held.sum() < n  # (the scene has conflicts to settle, and moves that pass)
    longer = 3.0 * np.linalg.norm(target - xy[:n], axis=1)
    pairs = safety.BoxPairs.find(xy[:n], longer, kw["yaw"], kw["size"], xy[n:], yaw[n:], size[n:])
    assert len(pairs.i) > len(safety.BoxPairs.find(xy[:n], longer / 3.0, kw["yaw"], kw["size"], xy[n:], yaw[n:],
                                                   size[n:]).i)  # fmt: skip
    shared, shared_held = safety.keep_clear(xy[:n], target, pairs=pairs, **kw)
    np.testing.assert_array_equal(shared, own)
    np.testing.assert_array_equal(shared_held, own_held)


def test_one_pair_search_for_two_sets_of_targets_gives_each_placed_check_its_own_answer():
    # the write checks a start of standing cars and then the plan's targets: one `BoxPairs` found for the
    # longer of the two `placed_reach`es of each car gives both `keep_clear_placed` checks the targets, holds
    # and called-off lane changes of their own searches (a dense random scene, some moves placed by SUMO
    # with a lane change)
    n, m = 60, 40
    rng, xy, yaw, size = _dense_boxes(5, n + m)
    heading = np.column_stack([np.cos(yaw[:n]), np.sin(yaw[:n])])
    plan = xy[:n] + rng.normal(0.0, 1.5, (n, 2))
    start = xy[:n] + heading * rng.uniform(0.0, 0.4, n)[:, None]
    placed, changing = rng.random(n) < 0.5, rng.random(n) < 0.3
    shift, own = np.where(changing, rng.choice([-3.2, 3.2], n), 0.0), rng.normal(0.0, 0.2, n)
    args = (placed, shift, own, changing)
    rest = (xy[n:], yaw[n:], size[n:])
    reach = np.maximum(*(safety.placed_reach(xy[:n], t, heading, *args) for t in (plan, start)))
    pairs = safety.BoxPairs.find(xy[:n], reach, yaw[:n], size[:n], *rest)
    answers = []
    for target in (plan, start):
        alone = safety.keep_clear_placed(xy[:n], target, yaw[:n], size[:n], *rest, *args, heading=heading)
        shared = safety.keep_clear_placed(xy[:n], target, yaw[:n], size[:n], *rest, *args, heading=heading,
                                          pairs=pairs)  # fmt: skip
        for a, b in zip(alone, shared):
            np.testing.assert_array_equal(a, b)
        answers.append(alone)
    assert 0 < answers[0][1].sum() < n and answers[0][2].any()  # (conflicts to settle, and a change called off)


@pytest.mark.parametrize("n, m, spread", [(60, 40, 60.0), (300, 0, 2000.0), (0, 5, 30.0), (7, 0, 0.0), (1, 1, 5.0)])
def test_box_pairs_are_every_pair_whose_circles_can_meet_with_the_numpy_geometry(n, m, spread):
    # the compiled pair search against all pairs by brute force, and its axes and extents against
    # model.metrics' numpy functions: dense and sparse scenes, no standing boxes, no moved ones, and
    # every box at one point (spread 0), about the origin so that cells cross it
    rng = np.random.default_rng(n + m)
    xy = rng.uniform(-0.5 * spread, 0.5 * spread, (n + m, 2))
    yaw = rng.uniform(-np.pi, np.pi, n + m)
    size = np.column_stack([rng.uniform(4.0, 12.0, n + m), rng.uniform(1.7, 2.6, n + m)])
    move = rng.uniform(0.0, 2.0, n)
    pairs = safety.BoxPairs.find(xy[:n], move, yaw[:n], size[:n], xy[n:], yaw[n:], size[n:])
    grown = size + 2.0 * safety.BOX_MARGIN_M
    radius = 0.5 * np.hypot(grown[:, 0], grown[:, 1]) + np.concatenate([move, np.zeros(m)])
    want = [(a, b) for a in range(n) for b in range(a + 1, n + m)
            if np.hypot(*(xy[a] - xy[b])) <= radius[a] + radius[b] + 1e-6]  # fmt: skip
    assert list(zip(pairs.i.tolist(), pairs.j.tolist())) == want
    if spread == 0.0:
        assert len(want) == n * (n - 1) // 2
    i, j = pairs.i, pairs.j
    axes = pair_axes(yaw[i], yaw[j])
    np.testing.assert_allclose(pairs.axes, axes, rtol=0, atol=1e-12)
    turns = pair_turns(axes)
    loose, exact = pair_extents(axes, grown[i], grown[j], turns), pair_extents(axes, size[i], size[j], turns)
    close = centres_overlap(xy[j] - xy[i], axes, loose)
    keep = np.clip(centres_separation(xy[j] - xy[i], axes, exact) + safety.CLOSE_PART_M, 0.0, safety.CLOSE_KEEP_M)
    np.testing.assert_allclose(pairs.extents, np.where(close[:, None], exact + keep[:, None], loose), rtol=0, atol=1e-12)
    in_pair = np.zeros(n, dtype=bool)
    in_pair[i], in_pair[j[j < n]] = True, True
    assert pairs.moved == in_pair.sum()


def test_pick_gives_the_items_at_the_rows_asked_for_whatever_their_order():
    """`pick` copies the list when the rows are every position in order, and otherwise gives the items
    at the rows asked for: in another order, repeated, a few, or none."""
    seq = ["a", "b", "c", "d"]
    for rows, want in [([0, 1, 2, 3], seq), ([0, 2, 1, 3], ["a", "c", "b", "d"]), ([0, 0, 2, 3], ["a", "a", "c", "d"]),
                       ([3, 2, 1, 0], ["d", "c", "b", "a"]), ([1, 3], ["b", "d"]), ([], [])]:  # fmt: skip
        got = safety.pick(seq, np.asarray(rows, dtype=np.int64))
        assert got == want and got is not seq, rows
    assert safety.pick([], np.zeros(0, dtype=np.int64)) == []


def test_near_any_finds_the_moved_boxes_that_could_come_within_the_margin_of_another():
    xy = np.array([[0.0, 0.0], [7.0, 0.0], [40.0, 0.0], [0.0, 3.0]])
    size = np.array([[5.0, 1.8]] * 4)  # (grown by the margin: half-diagonals of 3.1 m)
    still = xy.copy()
    assert safety.near_any(np.array([0, 2]), xy, still, size).tolist() == [True, False]  # (0: the boxes 1 and 3)
    moving = still.copy()
    moving[2] = [10.0, 0.0]  # 30 m towards box 1 this step
    assert safety.near_any(np.array([2]), xy, moving, size).tolist() == [True]
    assert safety.near_any(np.array([0]), xy[[1, 2]], still[[1, 2]], size[:2]).tolist() == [False]  # 33 m apart
