"""Real SUMO scenarios (1 s steps, buses, many signal programs) run through the bridge at 0.1 s."""

import json
from pathlib import Path

import pytest

from bridge.cli import main
from bridge.session import sumo_home

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "sumo_scenarios"
RESCO = ["cologne1", "cologne3", "cologne8", "ingolstadt1", "ingolstadt7"]


def _game(name: str) -> Path:
    return sumo_home() / "tools" / "game" / f"{name}.sumocfg"


@pytest.mark.parametrize("name", RESCO)
def test_resco_scenario_runs_with_learned_agents(name, tmp_path):
    cfg = SHARED / name / f"{name}.sumocfg"
    if not cfg.is_file():
        pytest.skip(f"third-party scenario not present at {cfg}")
    assert main(["run", str(cfg), "--policy", "cv", "--steps", "150", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["scenario_step_length_s"] == 1.0 and s["step_length_s"] == 0.1
    assert s["steps"] == 150 and s["learned_vehicle_steps"] > 0


@pytest.mark.parametrize("name", ["A10KW", "fkk_in"])
def test_sumo_game_scenario_runs_with_learned_agents(name, tmp_path):
    cfg = _game(name)
    if not cfg.is_file():
        pytest.skip(f"{cfg} is not in this eclipse-sumo wheel")
    assert main(["run", str(cfg), "--policy", "cv", "--steps", "150", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["steps"] == 150 and s["learned_vehicle_steps"] > 0
