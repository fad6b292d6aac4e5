"""Behaviour tests for model.metrics on small hand-made cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model import metrics as M

# ---------------------------------------------------------------------------------------------
# open loop
# ---------------------------------------------------------------------------------------------


def _straight(a: int, t: int) -> np.ndarray:
    x = np.arange(1, t + 1, dtype=float)[None, :].repeat(a, 0)
    return np.stack([x, np.zeros_like(x)], -1)  # [A, T, 2]


def test_constant_offset_gives_that_offset_as_ade_and_fde():
    gt = _straight(3, 80)
    pred = np.stack([gt + [0.0, 1.0], gt + [0.0, 3.0]])  # K=2: offsets 1 m and 3 m
    valid = np.ones((3, 80), bool)
    r = M.displacement_errors(pred, gt, valid, np.ones(3, bool))
    for h in (1, 3, 5, 8):
        assert r[f"ade_{h}s"].value == pytest.approx(1.0)
        assert r[f"fde_{h}s"].value == pytest.approx(1.0)
        assert r[f"min_ade_{h}s"].value == pytest.approx(1.0)
        assert r[f"ade_{h}s"].valid and r[f"ade_{h}s"].count == 3


def test_min_ade_takes_best_sample_per_agent():
    gt = _straight(2, 10)
    pred = np.stack([gt.copy(), gt.copy()])
    pred[0, 0] += [2.0, 0.0]  # agent 0: sample 1 is perfect
    pred[1, 1] += [4.0, 0.0]  # agent 1: sample 0 is perfect
    r = M.displacement_errors(pred, gt, np.ones((2, 10), bool), np.ones(2, bool), horizons_s=(1,))
    assert r["ade_1s"].value == pytest.approx(1.0)  # sample 0: (2 + 0) / 2
    assert r["min_ade_1s"].value == pytest.approx(0.0)
    assert r["min_fde_1s"].value == pytest.approx(0.0)


def test_ade_growing_error_and_fde_at_horizon_step():
    gt = _straight(1, 30)
    pred = gt[None].copy()
    pred[0, 0, :, 1] = 0.1 * np.arange(1, 31)  # error 0.1 m per step
    r = M.displacement_errors(pred, gt, np.ones((1, 30), bool), np.ones(1, bool), horizons_s=(1, 3))
    assert r["fde_1s"].value == pytest.approx(1.0)
    assert r["ade_1s"].value == pytest.approx(0.55)
    assert r["fde_3s"].value == pytest.approx(3.0)


def test_fde_excludes_agents_invalid_at_the_horizon_step():
    gt = _straight(2, 10)
    pred = (gt + [0.0, 1.0])[None]
    pred[0, 1] += [0.0, 5.0]  # agent 1 far off, but its last step is invalid
    valid = np.ones((2, 10), bool)
    valid[1, 9] = False
    r = M.displacement_errors(pred, gt, valid, np.ones(2, bool), horizons_s=(1,))
    assert r["fde_1s"].value == pytest.approx(1.0) and r["fde_1s"].count == 1
    assert r["ade_1s"].count == 2


def test_displacement_errors_with_no_valid_agent_are_invalid():
    gt = _straight(2, 10)
    r = M.displacement_errors(gt[None], gt, np.zeros((2, 10), bool), np.ones(2, bool), horizons_s=(1, 8))
    assert not r["ade_1s"].valid and math.isnan(r["ade_1s"].value)
    assert not r["min_fde_1s"].valid
    assert not r["ade_8s"].valid  # horizon longer than T


def test_displacement_errors_accept_torch_tensors():
    gt = torch.as_tensor(_straight(2, 10))
    r = M.displacement_errors(
        gt[None] + 1.0,
        gt,
        torch.ones(2, 10, dtype=torch.bool),
        torch.ones(2, dtype=torch.bool),
        horizons_s=(1,),
    )
    assert r["ade_1s"].value == pytest.approx(math.sqrt(2))


def test_mmd_of_identical_samples_is_zero_and_of_shifted_samples_positive():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 2))
    same = M.mmd(x, x.copy())
    shifted = M.mmd(x, x + 2.0)
    assert same.valid and same.value == pytest.approx(0.0, abs=1e-12)
    assert shifted.value > 0.1
    assert shifted.params["kernel"] == "gaussian" and shifted.params["bandwidth"] > 0


def test_mmd_large_sets_are_subsampled_deterministically():
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=5000), rng.normal(size=4000) + 0.5
    r1, r2 = M.mmd(x, y), M.mmd(x, y)
    assert r1.value == r2.value and r1.count == 2 * M.MMD_MAX_POINTS


def test_mmd_of_empty_input_is_invalid():
    assert not M.mmd(np.zeros((0, 2)), np.ones((5, 2))).valid


def test_heading_mmd_treats_wraparound_as_the_same_heading():
    a, t = 4, 5
    gt = np.full((a, t), np.pi - 1e-3)
    pred = np.full((1, a, t), -np.pi + 1e-3)
    ok = np.ones((a, t), bool)
    assert M.heading_mmd(pred, gt, ok, np.ones(a, bool), bandwidth=1.0).value < 1e-5
    assert M.heading_mmd(pred + np.pi, gt, ok, np.ones(a, bool), bandwidth=1.0).value > 0.1


def test_speed_and_position_mmd_use_only_valid_entries():
    a, t = 3, 6
    gt = np.ones((a, t))
    pred = np.ones((2, a, t))
    pred[:, :, -1] = 50.0  # garbage where the log is invalid
    ok = np.ones((a, t), bool)
    ok[:, -1] = False
    assert M.speed_mmd(pred, gt, ok, np.ones(a, bool)).value == pytest.approx(0.0, abs=1e-12)
    xy = _straight(a, t)
    assert M.position_mmd(xy[None] + 0.0, xy, ok, np.ones(a, bool)).value == pytest.approx(0.0, abs=1e-12)
    assert not M.speed_mmd(pred, gt, ok, np.zeros(a, bool)).valid


# ---------------------------------------------------------------------------------------------
# boxes
# ---------------------------------------------------------------------------------------------


def test_box_corners_of_rotated_box():
    c = M.box_corners([[1.0, 2.0]], [np.pi / 2], [[4.0, 2.0]])
    np.testing.assert_allclose(c[0], [[2.0, 4.0], [0.0, 4.0], [0.0, 0.0], [2.0, 0.0]], atol=1e-12)


def test_two_boxes_overlapping_at_an_angle_collide():
    # a 2 x 2 square turned 45 degrees pokes its corner 0.2 m into the rear of a 4 x 2 box
    xy = [[0.0, 0.0], [2.0 + math.sqrt(2) - 0.2, 0.0]]
    pairs = M.box_overlaps(xy, [0.0, math.pi / 4], [[4.0, 2.0], [2.0, 2.0]])
    assert pairs.tolist() == [[0, 1]]
    # the same corner 1 cm short of the box does not
    xy = [[0.0, 0.0], [2.0 + math.sqrt(2) + 0.01, 0.0]]
    assert M.box_overlaps(xy, [0.0, math.pi / 4], [[4.0, 2.0], [2.0, 2.0]]).shape == (0, 2)


def test_boxes_whose_axis_aligned_extents_overlap_but_outlines_do_not_are_not_a_collision():
    # the turned square's side faces the corner (2, 1) of the 4 x 2 box with a 5 cm gap; their
    # axis-aligned bounding boxes overlap in x and y
    centre = np.array([2.0, 1.0]) + 1.05 * np.array([1.0, 1.0]) / math.sqrt(2)
    pairs = M.box_overlaps([[0.0, 0.0], centre], [0.0, math.pi / 4], [[4.0, 2.0], [2.0, 2.0]])
    assert pairs.shape == (0, 2)
    d = M.distance_to_nearest_object([[0.0, 0.0], centre], [0.0, math.pi / 4], [[4.0, 2.0], [2.0, 2.0]])
    np.testing.assert_allclose(d, 0.05, atol=1e-9)


def test_two_near_touching_boxes_1cm_apart_do_not_collide():
    xy = [[0.0, 0.0], [4.01, 0.0], [0.0, 2.01]]  # bumper to bumper and side by side, 1 cm gaps
    yaw = [0.0, 0.0, 0.0]
    size = [[4.0, 2.0]] * 3
    assert M.box_overlaps(xy, yaw, size).shape == (0, 2)
    assert M.box_overlaps([[0.0, 0.0], [3.99, 0.0]], [0.0, 0.0], size[:2]).tolist() == [[0, 1]]


def test_rotated_near_touching_boxes_1cm_apart_do_not_collide():
    yaw = 0.7
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    xy = np.stack([np.zeros(2), fwd * 4.01])
    assert M.box_overlaps(xy, [yaw, yaw], [[4.0, 2.0]] * 2).shape == (0, 2)
    assert len(M.box_overlaps(np.stack([np.zeros(2), fwd * 3.99]), [yaw, yaw], [[4.0, 2.0]] * 2)) == 1


def test_collided_agents_marks_both_members_of_a_pair():
    hit = M.collided_agents(np.array([[0, 2]]), 4)
    assert hit.tolist() == [True, False, True, False]


def test_box_overlaps_runs_on_2000_random_boxes():
    rng = np.random.default_rng(0)
    n = 2000
    xy = rng.uniform(0, 1500, size=(n, 2))
    yaw = rng.uniform(-np.pi, np.pi, n)
    size = np.stack([rng.uniform(3.5, 12.0, n), rng.uniform(1.6, 2.6, n)], 1)
    pairs = M.box_overlaps(xy, yaw, size)
    assert pairs.ndim == 2 and pairs.shape[1] == 2
    assert (pairs[:, 0] < pairs[:, 1]).all()


def test_the_centre_test_of_box_pairs_agrees_with_the_corner_test():
    """`centres_overlap` (axes and extents once per pair, then centres only) decides as `corners_overlap`
    on 20,000 random pairs, touching pairs 1 cm apart and a box inside another."""
    rng = np.random.default_rng(1)
    n = 20000
    xi, xj = rng.uniform(-5, 5, (n, 2)), rng.uniform(-5, 5, (n, 2))
    yi, yj = rng.uniform(-4, 4, n), rng.uniform(-4, 4, n)
    si = np.stack([rng.uniform(1, 8, n), rng.uniform(0.5, 3, n)], 1)
    sj = np.stack([rng.uniform(1, 8, n), rng.uniform(0.5, 3, n)], 1)
    # a pair 1 cm apart end to end, and a small box inside a large one
    xi[:2], xj[:2], yi[:2], yj[:2] = [[0, 0], [0, 0]], [[4.51, 0], [0.5, 0]], [0.3, 0.0], [0.3, 0.1]
    si[:2], sj[:2] = [[4.5, 1.8], [12.0, 2.5]], [[4.5, 1.8], [1.0, 0.5]]
    xj[0] = xi[0] + 4.51 * np.array([np.cos(0.3), np.sin(0.3)])
    corner = M.corners_overlap(M.box_corners(xi, yi, si), M.box_corners(xj, yj, sj), yi, yj)
    axes = M.pair_axes(yi, yj)
    centre = M.centres_overlap(xj - xi, axes, M.pair_extents(axes, si, sj))
    assert 0.2 < corner.mean() < 0.4
    assert not centre[0] and centre[1]
    np.testing.assert_array_equal(centre, corner)


def test_distance_to_nearest_object_is_boundary_gap_or_negative_overlap():
    xy = [[0.0, 0.0], [6.0, 0.0], [0.0, 1.5]]
    d = M.distance_to_nearest_object(xy, [0.0, 0.0, 0.0], [[4.0, 2.0]] * 3)
    assert d[1] == pytest.approx(2.0)  # gap to box 0 along x
    assert d[0] == pytest.approx(-0.5) and d[2] == pytest.approx(-0.5)  # 0.5 m lateral overlap
    assert M.distance_to_nearest_object([[0.0, 0.0]], [0.0], [[4.0, 2.0]])[0] == 40.0


def test_time_to_collision_of_follower_closing_on_leader():
    xy = [[0.0, 0.0], [14.0, 0.5], [0.0, 30.0]]
    yaw = [0.0, 0.0, 0.0]
    speed = [10.0, 5.0, 10.0]
    ttc = M.time_to_collision(xy, yaw, speed, [[4.0, 2.0]] * 3)
    assert ttc[0] == pytest.approx((14.0 - 4.0) / 5.0)
    assert ttc[1] == 5.0  # nothing ahead of the leader
    assert ttc[2] == 5.0  # the third car is in another corridor


def test_time_to_collision_ignores_objects_outside_the_corridor_and_behind():
    xy = [[0.0, 0.0], [10.0, 2.5], [-10.0, 0.0]]
    ttc = M.time_to_collision(xy, [0.0] * 3, [10.0, 0.0, 20.0], [[4.0, 2.0]] * 3)
    assert ttc[0] == 5.0
    assert ttc[2] == pytest.approx(6.0 / 10.0)  # the one behind closes on agent 0 at 10 m/s


# ---------------------------------------------------------------------------------------------
# drivable area
# ---------------------------------------------------------------------------------------------


def _area() -> M.DrivableArea:
    lanes = [np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[120.0, -20.0], [120.0, -100.0]])]
    junction = np.array([[100.0, -5.0], [125.0, -5.0], [125.0, 5.0], [100.0, 5.0]])
    return M.DrivableArea(lanes, [3.5, 3.5], junctions=[junction])


def test_box_over_the_road_edge_is_offroad_and_one_on_the_lane_is_not():
    area = _area()
    size = [[4.0, 2.0], [4.0, 2.0]]
    off = area.boxes_offroad([[50.0, 0.0], [50.0, 1.5]], [0.0, 0.0], size)
    assert off.tolist() == [False, True]  # second box's left corners at y = 2.5 > 1.75 + 0.1


def test_points_within_tolerance_of_the_edge_are_on_road():
    area = _area()
    assert area.offroad([[50.0, 1.8], [50.0, 1.9], [-1.0, 0.0]]).tolist() == [False, True, False]


def test_point_inside_a_junction_polygon_is_not_offroad():
    area = _area()
    assert area.offroad([[112.0, 4.0], [112.0, 6.0]]).tolist() == [False, True]


def test_drivable_area_accepts_padded_lane_arrays():
    lanes = np.array([[[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]], [[0.0, 50.0], [10.0, 50.0], [99.0, 99.0]]])
    valid = np.array([[True, True, True], [True, True, False]])
    area = M.DrivableArea(lanes, [3.0, 3.0], lane_valid=valid)
    assert area.offroad([[15.0, 0.0], [15.0, 50.0], [50.0, 75.0]]).tolist() == [False, True, True]


def test_signed_distance_to_road_edge():
    area = _area()
    d = area.signed_distance([[50.0, 0.0], [50.0, 5.0], [112.0, 0.0], [50.0, 100.0]])
    assert d[0] == pytest.approx(-1.75)
    assert d[1] == pytest.approx(3.25)
    assert d[2] == pytest.approx(-5.0)  # inside the junction, 5 m from its edges
    assert d[3] == 40.0  # nothing near: clipped
    box = M.distance_to_road_edge(area, [[50.0, 0.0]], [0.0], [[4.0, 2.0]])
    assert box[0] == pytest.approx(-0.75)


# ---------------------------------------------------------------------------------------------
# red lights, rates
# ---------------------------------------------------------------------------------------------


def _one_line():
    stop = np.array([[[10.0, -2.0], [10.0, 2.0]]])  # vertical line at x = 10, traffic drives +x
    return stop, np.array([0.0])


def _count_crossings(xs, state, direction=None) -> int:
    stop, heading = _one_line()
    direction = heading if direction is None else direction
    total = 0
    for x0, x1 in zip(xs[:-1], xs[1:], strict=True):
        rows = M.red_light_crossings([[x0, 0.0]], [[x1, 0.0]], stop, direction, np.array([state]))
        total += len(rows)
    return total


def test_vehicle_crossing_a_red_stop_line_is_counted_once():
    # approaches, stops exactly on the line for a few steps, creeps on, then drives away
    xs = [7.0, 8.5, 9.6, 10.0, 10.0, 10.0, 10.2, 10.3, 11.0, 13.0]
    assert _count_crossings(xs, state=1) == 1
    rows = M.red_light_crossings([[9.5, 0.0]], [[10.5, 0.0]], *_one_line(), np.array([1]))
    assert rows.tolist() == [[0, 0]]


def test_crossing_on_green_counts_zero():
    assert _count_crossings([8.0, 9.5, 10.5, 12.0], state=3) == 0


def test_crossing_backwards_counts_zero():
    assert _count_crossings([12.0, 10.5, 9.5, 8.0], state=1) == 0


def test_crossing_beside_the_stop_line_counts_zero():
    stop, heading = _one_line()
    rows = M.red_light_crossings([[9.5, 5.0]], [[10.5, 5.0]], stop, heading, np.array([1]))
    assert rows.shape == (0, 2)


def test_stop_line_direction_as_vector_matches_heading():
    stop, _ = _one_line()
    prev = np.array([[9.0, 0.0], [11.0, 1.0]])
    now = np.array([[11.0, 0.0], [9.0, 1.0]])
    a = M.red_light_crossings(prev, now, stop, np.array([[3.0, 0.0]]), np.array([1]))
    b = M.red_light_crossings(prev, now, stop, np.array([np.pi]), np.array([1]))
    assert a.tolist() == [[0, 0]] and b.tolist() == [[1, 0]]


def test_rate_per_1000_vkm_and_zero_distance_is_invalid():
    r = M.rate_per_1000_vkm(3, 1500.0)
    assert r.valid and r.value == pytest.approx(2.0) and r.count == 3
    assert not M.rate_per_1000_vkm(0, 0.0).valid


# ---------------------------------------------------------------------------------------------
# realism
# ---------------------------------------------------------------------------------------------


def _realism_inputs(shift: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    k, a, t = 8, 5, 40
    log = {
        "linear_speed": rng.uniform(2, 25, size=(a, 1)) + rng.normal(0, 0.3, size=(a, t)),
        "distance_to_nearest_object": rng.uniform(2, 30, size=(a, 1)) + rng.normal(0, 0.5, size=(a, t)),
        "time_to_collision": np.clip(rng.uniform(0, 5, size=(a, t)), 0, 5),
    }
    sim = {n: v[None] + shift + rng.normal(0, 0.3, size=(k, a, t)) for n, v in log.items()}
    log_coll = np.zeros(a, bool)
    sim_coll = np.zeros((k, a), bool)
    if shift:
        sim_coll[:, 0] = True  # shifted rollouts also collide
    return sim, log, sim_coll, log_coll, np.zeros((k, a), bool), np.zeros(a, bool), np.ones((a, t), bool)


def test_log_is_more_likely_under_its_own_noisy_rollouts_than_under_shifted_ones():
    own = M.realism_scores(*_realism_inputs(0.0))
    shifted = M.realism_scores(*_realism_inputs(8.0))
    for name in ("linear_speed", "distance_to_nearest_object", "meta"):
        assert own[name].valid and shifted[name].valid
        assert own[name].value > shifted[name].value
    assert own["collision_indication"].value > shifted["collision_indication"].value
    assert 0 < shifted["meta"].value < own["meta"].value <= 1


def test_realism_params_state_bins_ranges_and_weights():
    r = M.realism_scores(*_realism_inputs(0.0))
    p = r["meta"].params
    assert p["weights"]["linear_speed"] == 0.09 and p["weights"]["collision_indication"] == 0.18
    assert p["features"]["linear_speed"] == {"bins": 10, "min": 0.0, "max": 35.0}
    assert r["linear_speed"].params["smoothing"] == 0.1
    assert "angular_speed" not in p["weights"]  # not given, not scored


def test_realism_with_no_valid_steps_is_invalid():
    sim, log, sc, lc, so, lo, valid = _realism_inputs(0.0)
    r = M.realism_scores(sim, log, sc, lc, so, lo, np.zeros_like(valid))
    assert not r["linear_speed"].valid and not r["collision_indication"].valid and not r["meta"].valid


def test_realism_perfect_bernoulli_match_scores_near_one():
    a, t = 3, 4
    valid = np.ones((a, t), bool)
    coll = np.array([True, False, False])
    r = M.realism_scores(
        {}, {}, np.tile(coll, (16, 1)), coll, np.zeros((16, a), bool), np.zeros(a, bool), valid
    )
    assert r["collision_indication"].value == pytest.approx(1.0, abs=1e-3)
    assert r["meta"].value == pytest.approx(1.0, abs=1e-3)


def test_kinematic_features_of_constant_turn():
    t = 20
    dt = 0.1
    v, w = 10.0, 0.2
    yaw = w * dt * np.arange(t)
    xy = np.stack([np.cumsum(v * dt * np.cos(yaw)), np.cumsum(v * dt * np.sin(yaw))], -1)[None]
    f = M.kinematic_features(xy, yaw[None], np.ones((1, t), bool), dt)
    assert np.isnan(f["linear_speed"][0, 0]) and np.isnan(f["linear_acceleration"][0, 1])
    np.testing.assert_allclose(f["linear_speed"][0, 1:-1], v, rtol=1e-3)
    np.testing.assert_allclose(f["angular_speed"][0, 1:-1], w, rtol=1e-9)
    np.testing.assert_allclose(f["linear_acceleration"][0, 2:-2], 0.0, atol=1e-6)


def test_move_off_counts_standing_agents_that_have_left_their_spot_after_a_second_in_log_and_samples():
    from model.metrics import move_off

    t = 20
    now = np.zeros((5, 2))
    now_speed = np.array([0.0, 0.0, 0.1, 8.0, 0.0])  # agent 3 drives: not standing
    gt = np.zeros((5, t, 2))
    gt[0, :, 0] = np.linspace(0.1, 2.0, t)  # moves off: 1 m after 1 s
    gt[3, :, 0] = np.linspace(0.8, 16.0, t)
    valid = np.ones((5, t), bool)
    valid[4, 9] = False  # not there at 1 s: not counted
    pred = np.zeros((2, 5, t, 2))
    pred[0, 0, :, 0] = np.linspace(0.1, 2.0, t)  # one of two samples moves agent 0 off
    pred[1, 2, :, 1] = np.linspace(0.1, 2.0, t)  # and one moves agent 2, which the log keeps standing
    r = move_off(now, now_speed, pred, gt, valid, np.ones(5, bool), dt=0.1, horizon_s=1.0)
    assert r["logged_share"].count == 3  # agents 0, 1, 2
    assert r["logged_share"].value == pytest.approx(1 / 3)
    assert r["sampled_share"].value == pytest.approx((0.5 + 0.0 + 0.5) / 3)
    assert r["logged_m"].value == pytest.approx(1.0 / 3)
    assert r["sampled_m"].value == pytest.approx((0.5 + 0.0 + 0.5) / 3)
    assert not move_off(now, now_speed, pred, gt, valid, np.ones(5, bool), horizon_s=5.0)["logged_share"].valid
