"""The bundled checkpoint driving SUMO for real."""

import json
from pathlib import Path

import libsumo

from bridge.cli import main
from bridge.config import RunConfig
from bridge.loop import Loop
from bridge.policies import default_checkpoint
from model.checkpoint import load_checkpoint

NETWORKS = Path(__file__).resolve().parents[2] / "networks"


def _run(grid_cfg, out, **kw) -> dict:
    cfg = RunConfig(scenario=str(grid_cfg), policy="tsdit", out=str(out), progress=False, threads=1, **kw)
    return Loop(cfg.validate()).run()


def test_bundled_checkpoint_drives_the_grid_without_collisions(grid_cfg, tmp_path):
    s = _run(grid_cfg, tmp_path, steps=400, seed=0)
    assert s["checkpoint"] == str(default_checkpoint())
    assert s["sampling_steps"] == load_checkpoint(default_checkpoint())[0].cfg.sampling_steps
    assert s["candidates"] == RunConfig.candidates == 1  # the model's one sample (more: --candidates)
    # the layer starts cars itself only inside junctions and at their exits (anywhere with --move-off)
    assert s["move_off"] is RunConfig.move_off is False
    assert s["events"]["interventions"].get("move_off", 0) < 0.02 * s["learned_vehicle_steps"]
    assert s["learned_vehicle_steps"] > 1000
    assert s["events"]["collisions"] == 0 and s["events"]["teleports"] == 0
    mon = json.loads((tmp_path / "monitor.json").read_text())
    assert mon["learned"]["collisions"] == 0


def test_learned_run_is_deterministic_for_a_seed(grid_cfg, tmp_path):
    a = _run(grid_cfg, tmp_path / "a", steps=200, seed=5)
    b = _run(grid_cfg, tmp_path / "b", steps=200, seed=5)
    for s in (a, b):
        s.pop("wall_s"), s.pop("timing_ms_per_step")
    assert a == b
    body = lambda run: (tmp_path / run / "fcd.xml").read_bytes().split(b"-->", 1)[1]  # noqa: E731
    assert body("a") == body("b")


def test_info_describes_the_bundled_checkpoint(capsys):
    assert main(["info"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["preset"] == "tsdit-s" and info["parameters"] > 100_000
    assert info["validation"] and info["training_data"]


def test_a_checkpoint_that_reads_own_signals_drives_the_grid_and_differs_from_one_that_does_not(grid_cfg, tmp_path):
    """The whole path of `own_signal`: the policy asks the loop for each car's own stop line, the
    model reads it (the same weights without the option drive otherwise), and nothing unsafe happens."""
    from bridge.policies import TSDiTPolicy
    from model.checkpoint import save_checkpoint
    from model.tsdit import TSDiT

    bundled, _ = load_checkpoint(default_checkpoint())
    own = TSDiT(bundled.cfg.replace(own_signal=True), bundled.norm)
    own.load_state_dict(bundled.state_dict())
    path = save_checkpoint(tmp_path / "own.pt", own)
    policy = TSDiTPolicy(path, threads=1)
    assert policy.reads_own_signal and not TSDiTPolicy(default_checkpoint(), threads=1).reads_own_signal
    s = _run(grid_cfg, tmp_path / "own", steps=300, seed=0, checkpoint=str(path))
    _run(grid_cfg, tmp_path / "plain", steps=300, seed=0)  # the same weights, not reading it
    assert s["events"]["collisions"] == 0 and s["events"]["teleports"] == 0
    assert s["learned_vehicle_steps"] > 1000
    body = lambda run: (tmp_path / run / "fcd.xml").read_bytes().split(b"-->", 1)[1]  # noqa: E731
    assert body("own") != body("plain")


def test_with_a_tenth_of_the_grid_learned_no_sumo_driver_runs_into_a_learned_car(grid_cfg, tmp_path):
    """Mixed traffic, the bundled checkpoint driving a tenth of the grid's cars. SUMO's drivers expect a car
    inside a junction to leave it: before the layer kept learned cars moving there, a learned left-turner
    crept across an oncoming lane at 2 m/s and a SUMO car drove into it at 11 m/s (115 s, seed 0)."""
    s = _run(grid_cfg, tmp_path, steps=1200, seed=0, learned="ratio:0.1", fcd=False)
    assert 0 < s["vehicles"]["learned"] < s["vehicles"]["seen"]
    assert s["events"]["collisions"] == 0 and s["events"]["teleports"] == 0
    assert s["events"]["interventions"].get("move_off", 0) > 0  # (the layer started cars inside junctions)


def test_a_learned_car_on_the_on_ramp_merges_as_sumos_driver_where_sumos_gap_check_refuses_its_change(tmp_path):
    """Mixed traffic on the highway, half of it learned. A change the route needs (off the on-ramp's acceleration
    lane before it ends) that SUMO's own gap check refuses is SUMO's driver's to make. Made without that check, a
    learned car merged 0.35 m ahead of a SUMO car 10 m/s faster, which hit it (27.5 s, seed 1)."""
    modes = {}  # (steps done, vehicle) -> SUMO's speed mode: 0 while the bridge drives it, 31 while SUMO's driver does

    def on_step(k, _stats):
        modes.update(((k, v), libsumo.vehicle.getSpeedMode(v)) for v in libsumo.vehicle.getIDList())

    cfg = RunConfig(scenario=str(NETWORKS / "highway" / "highway.sumocfg"), policy="tsdit", out=str(tmp_path),
                    progress=False, threads=1, steps=320, seed=1, learned="ratio:0.5")  # fmt: skip
    s = Loop(cfg.validate(), on_step=on_step).run()
    assert 0 < s["vehicles"]["learned"] < s["vehicles"]["seen"]
    assert s["events"]["collisions"] == 0 and s["events"]["teleports"] == 0
    rows = [line.split(",") for line in (tmp_path / "interventions.csv").read_text().splitlines()[1:]]
    # handed over on the acceleration lane (merge0_accelEnd0_0: y 50.49, x 1001-1246, net coordinates)
    merges = [r for r in rows if r[2:4] == ["handback", "merge"]]
    assert merges and all(1001 < float(r[4]) < 1246 and abs(float(r[5]) - 50.49) < 0.1 for r in merges)
    # SUMO's driver has it for MERGE_S (30 steps), then the bridge again
    for r in merges:
        k, vid = round(float(r[0]) / 0.1) + 1, r[1]  # (steps done after the write that handed it over)
        assert {modes[k + j, vid] for j in range(30)} == {31}
        assert modes[k + 30, vid] == 0


def _arterial_held_on_junction(tmp_path, steps: int, learned: str, on_step) -> tuple[list[list[str]], list[list[str]]]:
    """Run the arterial with the model (seed 0, `learned`) for `steps` with no collision and no teleport; returns
    the rows of interventions.csv and those of its `held_on_junction` hand-backs."""
    cfg = RunConfig(scenario=str(NETWORKS / "arterial" / "arterial.sumocfg"), policy="tsdit", out=str(tmp_path),
                    progress=False, threads=1, steps=steps, seed=0, learned=learned, fcd=False)  # fmt: skip
    s = Loop(cfg.validate(), on_step=on_step).run()
    assert s["events"]["collisions"] == 0 and s["events"]["teleports"] == 0
    rows = [line.split(",") for line in (tmp_path / "interventions.csv").read_text().splitlines()[1:]]
    return rows, [r for r in rows if r[2:4] == ["handback", "held_on_junction"]]


def test_a_learned_truck_the_box_check_holds_on_a_junction_is_taken_off_it_by_sumos_driver(tmp_path):
    """Mixed traffic on the arterial, half of it learned (seed 0, 275 s). A learned 12 m truck leaving a left
    turn at J2 came within 4 cm of a SUMO truck waiting at the red light of another entry, its back across
    that entry, and the box check held it there; the SUMO truck drove into it at green (271 s). Held for
    HELD_S on the junction, it is SUMO's driver's for MERGE_S: it drives on off the junction, and is
    learned again after."""
    modes = {}  # (steps done, vehicle) -> SUMO's speed mode, for the truck

    def on_step(k, _stats):
        if "arterial_158" in libsumo.vehicle.getIDList():
            modes[k] = libsumo.vehicle.getSpeedMode("arterial_158")

    rows, held = _arterial_held_on_junction(tmp_path, 2750, "ratio:0.5", on_step)
    assert [r[1] for r in held] == ["arterial_158"]
    k = round(float(held[0][0]) / 0.1) + 1  # (steps done after the write that handed it over)
    # held on the junction (box_overlap) the HELD_S before
    assert sum(r[1] == "arterial_158" and r[3] == "box_overlap" and k - 12 < float(r[0]) / 0.1 < k for r in rows) == 10
    assert {modes[k + j] for j in range(30)} == {31} and modes[k + 30] == 0


def test_a_learned_car_held_inside_a_junction_by_sumos_vehicles_alone_is_taken_on_by_sumos_driver(tmp_path):
    """The arterial, 10 % of it learned (seed 0). A SUMO truck waiting inside J5 to turn left (from 117 s) stuck
    its corner into the oncoming lane; a learned car going straight was held against it by the box check (143.8
    s), and the truck waited for that car. Both stood until the end of the run. With no other learned vehicle
    near, the car held there for HELD_S is SUMO's driver's: it drives off the junction, and the truck turns."""
    seen = {}  # vehicle -> (lane, position) at each step done

    def on_step(k, _stats):
        for v in ("arterial_102", "arterial_24"):
            if v in libsumo.vehicle.getIDList():
                seen.setdefault(v, {})[k] = (libsumo.vehicle.getLaneID(v), libsumo.vehicle.getLanePosition(v))

    _rows, held = _arterial_held_on_junction(tmp_path, 1700, "ratio:0.1", on_step)
    assert [r[1] for r in held] == ["arterial_102"] and 144.0 < float(held[0][0]) < 160.0
    car, truck = seen["arterial_102"], seen["arterial_24"]
    assert car[1440][0] == ":J5_4_1" and truck[1440][0] == ":J5_13_0"  # side by side inside J5, both standing
    assert not car[1700][0].startswith(":J5")  # off the junction
    assert truck[1700] != truck[1440]  # the truck went on too
