import json
import subprocess
import xml.etree.ElementTree as ET

import pytest

from bridge import safety
from bridge.config import RunConfig
from bridge.loop import Loop
from bridge.select import LearnedSelector
from bridge.session import sumo_binary, sumo_environment


def _run(cfg_path, out, **kw) -> dict:
    cfg = RunConfig(scenario=str(cfg_path), out=str(out), progress=False, **kw).validate()
    return Loop(cfg).run()


def _tripinfos(path):
    root = ET.parse(path).getroot()
    return sorted(
        (t.get("id"), t.get("depart"), t.get("arrival"), t.get("duration"), t.get("routeLength"))
        for t in root.iter("tripinfo")
    )


def test_sumo_policy_reproduces_plain_sumo_tripinfo(grid_cfg, tmp_path):
    steps = 3000
    summary = _run(grid_cfg, tmp_path / "bridge", policy="sumo", steps=steps, seed=7)
    assert summary["vehicles"]["learned"] == 0 and summary["learned_vehicle_steps"] == 0
    plain = tmp_path / "plain"
    plain.mkdir()
    end = f"{(steps + 1) * 0.1:g}"
    subprocess.run(
        [str(sumo_binary()), "-c", str(grid_cfg), "--step-length", "0.1", "--seed", "7", "--end", end,
         "--collision.action", "warn", "--collision.check-junctions", "true", "--collision.mingap-factor", "0",
         "--tripinfo-output", str(plain / "tripinfo.xml"), "--no-step-log", "true"],
        check=True, env={**__import__("os").environ, **sumo_environment()}, capture_output=True,
    )  # fmt: skip
    ours, theirs = _tripinfos(tmp_path / "bridge" / "tripinfo.xml"), _tripinfos(plain / "tripinfo.xml")
    assert len(ours) > 50
    assert ours == theirs


def test_vehicles_entering_and_leaving_mid_run_are_handled(grid_cfg, tmp_path):
    s = _run(grid_cfg, tmp_path, policy="cv", steps=600, seed=0, safety=False)
    assert s["steps"] == 600
    assert s["vehicles"]["seen"] > 20  # vehicles kept departing during the run
    assert s["vehicles"]["arrived"] + s["vehicles"]["released_at_route_end"] > 5  # and leaving
    assert s["learned_vehicle_steps"] > 1000
    for name in ("summary.json", "fcd.xml", "tripinfo.xml", "collisions.xml"):
        assert (tmp_path / name).is_file()
    ET.parse(tmp_path / "fcd.xml")
    ET.parse(tmp_path / "collisions.xml")
    assert json.loads((tmp_path / "summary.json").read_text())["policy"] == "cv"


def test_cv_collisions_are_detected_not_teleported(grid_cfg, tmp_path):
    """Constant velocity drives through leaders: SUMO must report those collisions (action warn)."""
    s = _run(grid_cfg, tmp_path, policy="cv", steps=1500, seed=0, safety=False)
    root = ET.parse(tmp_path / "collisions.xml").getroot()
    assert s["events"]["collisions"] > 0
    assert len(list(root.iter("collision"))) >= s["events"]["collisions"]
    assert s["events"]["teleports"] == 0
    assert s["events"]["interventions"] == {}


def test_safety_layer_prevents_the_collisions_of_constant_velocity(grid_cfg, tmp_path):
    s = _run(grid_cfg, tmp_path, policy="cv", steps=1500, seed=0, safety=True)
    assert s["events"]["collisions"] == 0
    assert s["events"]["interventions"]["leader_gap"] > 0
    assert s["events"]["interventions"]["red_light"] > 0


def test_every_intervention_and_hand_back_is_a_row_of_interventions_csv(grid_cfg, tmp_path):
    import collections
    import csv

    s = _run(grid_cfg, tmp_path, policy="cv", steps=1500, seed=0, safety=True)
    with open(tmp_path / "interventions.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    counted = collections.Counter((r["kind"], r["cause"]) for r in rows)
    expected = {("intervention", c): n for c, n in s["events"]["interventions"].items()}
    expected.update({("handback", c): n for c, n in s["events"]["handbacks"].items()})
    assert counted == {k: n for k, n in expected.items() if n}
    assert counted[("intervention", "leader_gap")] > 0
    times = [float(r["time_s"]) for r in rows]
    assert times == sorted(times) and all(r["vehicle"] for r in rows)


def test_every_learned_step_is_written_once_and_most_as_speed_commands(grid_cfg, tmp_path):
    """Most learned steps follow the lane (one setSpeed); each step is written one way or the other."""
    s = _run(grid_cfg, tmp_path, policy="tsdit", steps=600, seed=0)
    moves = s["events"]["moves"]
    assert moves["along"] + moves["xy"] == s["learned_vehicle_steps"] > 0
    assert moves["along"] > 0.5 * s["learned_vehicle_steps"]


def test_a_tracked_plan_keeps_a_steady_speed_starts_a_delayed_start_now_and_brakes_for_a_planned_stop():
    import numpy as np

    from bridge.loop import tracked_speed

    v = tracked_speed(np.array([10.0, 0.0, 10.0, 0.0]), np.array([10.0, 0.25, 5.0, 0.0]), 1.0, 0.1)
    assert v[0] == pytest.approx(10.0)  # at constant speed the plan's point a second ahead is 10 m on
    assert v[1] == pytest.approx(0.05)  # a start planned in 0.5 s (2 m/s^2) begins at its mean 0.5 m/s^2
    assert v[2] == pytest.approx(9.0)  # a stop planned within the second: braking at 10 m/s^2 now
    assert v[3] == 0.0  # a plan that stands stands


def test_a_start_that_each_plan_puts_a_little_later_comes_only_when_the_loop_follows_more_than_the_next_step(
    grid_cfg, tmp_path
):
    """A policy whose every plan keeps the current speed for 0.5 s and only then accelerates (as the model
    hedges a start): following each plan's next step, a car the safety layer has stopped never moves
    again by its plan (the layer's own starts, inside junctions and at their exits, aside); following its
    mean acceleration over 1 s (the default), it does."""
    import numpy as np
    import torch

    from bridge.policies import ConstantVelocityPolicy, Plan

    class Hesitant(ConstantVelocityPolicy):
        def plan(self, scene, seed):
            rows = torch.nonzero(scene.predicted).flatten().numpy()  # [A_p]
            now = scene.agent_state[rows, -1].double().numpy()  # [A_p, 4]
            t = np.arange(1, 81) * scene.dt  # [T] s
            s = now[:, 3, None] * t + 0.5 * 2.0 * np.maximum(t - 0.5, 0.0) ** 2  # [A_p, T] m along the heading
            heading = np.stack([np.cos(now[:, 2]), np.sin(now[:, 2])], -1)  # [A_p, 2]
            xy = now[:, None, :2] + s[..., None] * heading[:, None]  # [A_p, T, 2]
            speed = np.diff(np.concatenate([np.zeros((len(rows), 1)), s], 1), axis=1) / scene.dt
            return Plan(rows, xy, np.repeat(now[:, 2:3], 80, 1), speed, np.ones(s.shape, bool))

    def restarts(track_s: float) -> int:
        out = tmp_path / f"track{track_s}"
        cfg = RunConfig(scenario=str(grid_cfg), policy="cv", steps=900, track_s=track_s, out=str(out),
                        progress=False).validate()  # fmt: skip
        Loop(cfg, policy=Hesitant()).run()
        stood, n = set(), 0
        for step in ET.parse(out / "fcd.xml").getroot().iter("timestep"):
            for veh in step.iter("vehicle"):
                vid, v = veh.get("id"), float(veh.get("speed"))
                # (a car standing where the layer starts cars itself is not counted: on a junction's lane, or at
                # its exit, within 12 + 12 m of the lane's start for the grid's longest vehicle)
                if v < 0.1 and not (veh.get("lane").startswith(":") or float(veh.get("pos")) < 24.0):
                    stood.add(vid)
                elif v > 2.0 and vid in stood:
                    stood.discard(vid)
                    n += 1
        return n

    assert restarts(0.0) == 0
    assert restarts(1.0) >= 5


def test_each_learned_vehicle_follows_the_fastest_of_its_samples_that_the_safety_layer_accepts(grid_cfg, tmp_path,
                                                                                             straight_samples):
    """A policy with three samples a replan: keep the speed, gain 1 m/s^2, gain 30 m/s^2 (beyond every car's
    limit). Of them each car takes the fastest the layer lets through unchanged: no step is corrected for its
    acceleration (the reckless sample alone is corrected at a good share of steps), and the cars drive
    faster than with the first sample alone (constant speed never regains what the layer takes from it)."""
    import numpy as np

    from bridge.policies import ConstantVelocityPolicy

    class Gains(ConstantVelocityPolicy):
        stochastic = True

        def __init__(self, gains):
            super().__init__()
            self.gains = np.array(gains)  # [K] m/s^2

        def samples(self, scene, seed, k):
            return straight_samples(scene, lambda v: v, lambda v: self.gains[:k, None])

        def plan(self, scene, seed):
            return self.samples(scene, seed, 1).take(np.zeros(int(scene.predicted.sum()), dtype=np.int64))

    def run(name, gains, candidates):
        cfg = RunConfig(scenario=str(grid_cfg), policy="cv", steps=600, candidates=candidates, fcd=False,
                        out=str(tmp_path / name), progress=False).validate()  # fmt: skip
        s = Loop(cfg, policy=Gains(gains)).run()
        return s, s["events"]["interventions"].get("accel_limit", 0) / s["learned_vehicle_steps"]

    chosen, chosen_accel = run("chosen", (0.0, 1.0, 30.0), 3)
    first, _ = run("first", (0.0, 1.0, 30.0), 1)
    _, reckless_accel = run("reckless", (30.0,), 1)
    assert chosen["candidates"] == 3 and first["candidates"] == 1
    assert chosen_accel == 0.0 and reckless_accel > 0.05
    assert chosen["traffic"]["mean_speed_mps"] > 1.2 * first["traffic"]["mean_speed_mps"]  # (measured: 5.95 against 4.74)


def test_with_move_off_the_layer_starts_cars_whose_driver_never_moves_off_and_only_those(grid_cfg, tmp_path, straight):
    """A driver that gains 1 m/s^2 while it moves and never starts from standing (slower than 0.5 m/s). On
    its own, every car the lights or the queues stop on a road stays there; the layer starts only the cars
    that stand or creep on a junction's lane they could leave, or stand at a junction's exit (their back
    within the longest vehicle's length of their lane's start: the grid's trucks are 12 m). With
    `move_off` it also starts a car anywhere on a road where nothing ahead holds it, counted for each step
    it does; the traffic then keeps moving, with no collision."""
    import numpy as np

    def never_starts():
        standing = lambda v: v < safety.MOVE_OFF_BELOW_MPS
        return straight(lambda v: np.where(standing(v), 0.0, v), lambda v: np.where(standing(v), 0.0, 1.0))

    def run(name, move_off):
        cfg = RunConfig(scenario=str(grid_cfg), policy="cv", steps=900, move_off=move_off,
                        out=str(tmp_path / name), progress=False).validate()  # fmt: skip
        return Loop(cfg, policy=never_starts()).run()

    def kicked_at(name) -> list[tuple[str, float]]:  # the lane and position of each vehicle the layer started
        rows = [r.split(",") for r in (tmp_path / name / "interventions.csv").read_text().splitlines()[1:]]
        kicks = {(float(r[0]), r[1]) for r in rows if r[3] == "move_off"}
        at = []
        for step in ET.parse(tmp_path / name / "fcd.xml").getroot().iter("timestep"):
            t = round(float(step.get("time")), 2)
            at += [(v.get("lane"), float(v.get("pos"))) for v in step.iter("vehicle") if (t, v.get("id")) in kicks]
        assert len(at) == len(kicks)
        return at

    near_junctions = lambda at: [lane.startswith(":") or pos < 12.0 + 12.0 for lane, pos in at]  # noqa: E731
    started, stuck = run("started", True), run("stuck", False)
    assert started["move_off"] and not stuck["move_off"]
    assert any(lane.startswith(":") for lane, _ in kicked_at("stuck")) and all(near_junctions(kicked_at("stuck")))
    assert not all(near_junctions(kicked_at("started")))
    kicks = started["events"]["interventions"].get("move_off", 0)
    assert stuck["events"]["interventions"]["move_off"] < kicks < 0.05 * started["learned_vehicle_steps"]
    assert started["events"]["collisions"] == 0
    monitor = json.loads((tmp_path / "started" / "monitor.json").read_text())
    assert monitor["all"]["collisions"] == 0 and monitor["all"]["red_light_violations"] == 0
    # (measured: 5.45 against 3.50 m/s, 440 against 200 veh/h, 185 and 22 starts; the rest wait at red lights and
    # behind them)
    assert started["traffic"]["mean_speed_mps"] > 1.2 * stuck["traffic"]["mean_speed_mps"]
    assert started["traffic"]["throughput_veh_per_h"] > 1.5 * stuck["traffic"]["throughput_veh_per_h"]


def test_ratio_selection_is_deterministic_and_seeded():
    ids = [f"veh{i}" for i in range(2000)]
    a = [LearnedSelector.parse("ratio:0.3", seed=1).chooses(v, "car", "passenger") for v in ids]
    b = [LearnedSelector.parse("ratio:0.3", seed=1).chooses(v, "car", "passenger") for v in reversed(ids)]
    c = [LearnedSelector.parse("ratio:0.3", seed=2).chooses(v, "car", "passenger") for v in ids]
    assert a == b[::-1]
    assert a != c
    assert 0.25 < sum(a) / len(a) < 0.35


def test_selectors_pick_by_type_class_and_id():
    assert LearnedSelector.parse("type:truck").chooses("x", "truck", "truck")
    assert not LearnedSelector.parse("type:truck").chooses("x", "car", "passenger")
    assert LearnedSelector.parse("class:passenger").chooses("x", "car", "passenger")
    assert LearnedSelector.parse("ids:grid_1.*").chooses("grid_12", "car", "passenger")
    assert not LearnedSelector.parse("ids:grid_1.*").chooses("grid_2", "car", "passenger")
    assert not LearnedSelector.parse("none").chooses("x", "car", "passenger")


def test_learned_subset_leaves_the_rest_to_sumo(grid_cfg, tmp_path):
    s = _run(grid_cfg, tmp_path, policy="cv", steps=600, learned="type:truck")
    assert 0 < s["vehicles"]["learned"] < s["vehicles"]["seen"]


@pytest.mark.parametrize("seed", [3])
def test_same_seed_gives_identical_outputs(grid_cfg, tmp_path, seed):
    a = _run(grid_cfg, tmp_path / "a", policy="cv", steps=400, seed=seed)
    b = _run(grid_cfg, tmp_path / "b", policy="cv", steps=400, seed=seed)
    for s in (a, b):
        s.pop("wall_s"), s.pop("timing_ms_per_step")
    assert a == b
    # SUMO's header comment holds the wall-clock time and the output paths; everything after it must match
    body = lambda run: (tmp_path / run / "fcd.xml").read_bytes().split(b"-->", 1)[1]  # noqa: E731
    assert body("a") == body("b") and len(body("a")) > 10_000


def test_what_exists_before_the_run_is_kept_from_the_garbage_collector_only_while_it_runs(grid_cfg, tmp_path):
    import gc

    frozen = []
    cfg = RunConfig(scenario=str(grid_cfg), out=str(tmp_path), progress=False, policy="cv", steps=5).validate()
    Loop(cfg, on_step=lambda k, st: frozen.append(gc.get_freeze_count())).run()
    assert len(frozen) == 5 and min(frozen) > 1000  # the policy, the map, the modules
    assert gc.get_freeze_count() == 0


def _replans_of_a_reading_policy(grid_cfg, tmp_path, check, **reads) -> list:
    """The grid for 400 steps, 60 % learned, replanning every 10 steps, under a constant-velocity
    policy with the `reads` flags set: `check(loop, ids, scene)` runs at every replan (`ids`: SUMO's
    vehicles in the frame's order) and what it returns is kept, one entry per replan."""
    import libsumo

    from bridge.policies import ConstantVelocityPolicy

    seen, run = [], {}

    class Reading(ConstantVelocityPolicy):
        def plan(self, scene, seed):
            seen.append(check(run["loop"], libsumo.vehicle.getIDList(), scene))
            return super().plan(scene, seed)

    for flag, value in reads.items():
        setattr(Reading, flag, value)
    cfg = RunConfig(scenario=str(grid_cfg), policy="cv", learned="ratio:0.6", steps=400, replan_every=10,
                    out=str(tmp_path), progress=False).validate()  # fmt: skip
    run["loop"] = Loop(cfg, policy=Reading())
    run["loop"].run()
    assert len(seen) >= 30
    return seen


def test_a_policy_that_reads_routes_gets_each_learned_vehicles_route_ahead_as_sumo_reports_it(grid_cfg, tmp_path):
    """The loop finds each learned vehicle's route ahead from its survey: at every replan the points
    are those `route_points` asks SUMO for (the recorder's); SUMO's vehicles get none."""
    import libsumo
    import numpy as np

    from bridge.route import RouteAhead, route_points

    def check(loop, ids, scene):
        got, valid, learned = scene.agent_route.numpy(), scene.agent_route_valid.numpy(), scene.predicted.numpy()
        want, want_valid = route_points(RouteAhead(libsumo, loop.map.origin), [v for v, m in zip(ids, learned) if m])
        assert np.array_equal(valid[learned], want_valid)
        # (kept paths, sampled from another start: 1 m samples cut a corner by at most 0.35 m)
        np.testing.assert_allclose(got[learned], want, atol=0.36)
        assert not valid[~learned].any()
        return int(want_valid.sum()), int((~learned).sum())

    seen = _replans_of_a_reading_policy(grid_cfg, tmp_path, check, reads_route=True)
    assert sum(n for n, _ in seen) > 1000 and sum(sumo for _, sumo in seen) > 30


def test_a_policy_that_reads_own_signals_gets_each_learned_vehicles_link_as_sumo_reports_it(grid_cfg, tmp_path):
    """The loop finds each learned vehicle's own stop line from its survey (no SUMO calls of its own):
    at every replan it is the one `read_own_signals` asks SUMO for (the recorder's, what a model
    reading it was trained on); SUMO's vehicles are marked not known."""
    import libsumo
    import numpy as np

    from bridge.observe import read_own_signals
    from model.scene import OWN_SIGNAL_UNKNOWN

    def check(loop, ids, scene):
        got, learned = scene.agent_signal.numpy(), scene.predicted.numpy()
        want = read_own_signals(libsumo, loop.signals, [v for v, m in zip(ids, learned) if m])
        assert np.array_equal(got[learned], want)
        assert (got[~learned] == OWN_SIGNAL_UNKNOWN).all()
        return int((want >= 0).sum()), int((~learned).sum())

    seen = _replans_of_a_reading_policy(grid_cfg, tmp_path, check, reads_own_signal=True)
    assert sum(own for own, _ in seen) > 100 and sum(sumo for _, sumo in seen) > 30
