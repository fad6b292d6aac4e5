"""Bad input: one line on stderr naming the file and the problem, exit code 2, no traceback."""

import json
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

import pytest

from bridge.cli import main


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def test_missing_sumocfg_exits_2(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.sumocfg"), "--policy", "cv"]) == 2
    assert "nope.sumocfg: no such file" in _err(capsys)


def test_malformed_sumocfg_exits_2(tmp_path, capsys):
    cfg = tmp_path / "bad.sumocfg"
    cfg.write_text("<configuration><input><net-file value='x.net.xml'/></input>")
    assert main(["run", str(cfg), "--policy", "cv"]) == 2
    assert "bad.sumocfg: malformed XML" in _err(capsys)


def test_empty_sumocfg_exits_2(tmp_path, capsys):
    cfg = tmp_path / "empty.sumocfg"
    cfg.write_text("")
    assert main(["run", str(cfg)]) == 2
    assert "empty.sumocfg: the file is empty" in _err(capsys)


def test_config_pointing_at_missing_files_exits_2(tmp_path, capsys):
    cfg = tmp_path / "x.sumocfg"
    cfg.write_text("<configuration><input><net-file value='missing.net.xml'/></input></configuration>")
    assert main(["run", str(cfg), "--policy", "cv"]) == 2
    assert "net-file 'missing.net.xml' does not exist" in _err(capsys)


def test_network_without_drivable_lanes_exits_2(tmp_path, capsys):
    net = tmp_path / "walk.net.xml"
    net.write_text(
        '<net version="1.20"><location netOffset="0,0" convBoundary="0,0,100,0" origBoundary="0,0,100,0" projParameter="!"/>'
        '<edge id="e" from="a" to="b"><lane id="e_0" index="0" allow="pedestrian" speed="2" length="100" shape="0,0 100,0"/></edge>'
        '<junction id="a" type="dead_end" x="0" y="0" incLanes="" intLanes="" shape="0,1 0,-1"/>'
        '<junction id="b" type="dead_end" x="100" y="0" incLanes="e_0" intLanes="" shape="100,1 100,-1"/></net>'
    )
    cfg = tmp_path / "walk.sumocfg"
    cfg.write_text("<configuration><input><net-file value='walk.net.xml'/></input></configuration>")
    assert main(["run", str(cfg), "--policy", "cv", "--out", str(tmp_path / "o")]) == 2
    assert "walk.net.xml: the network has no drivable lanes" in _err(capsys)


def test_unknown_learned_selector_exits_2(grid_cfg, tmp_path, capsys):
    assert main(["run", str(grid_cfg), "--policy", "cv", "--learned", "colour:red", "--out", str(tmp_path)]) == 2
    assert "--learned: unknown selector 'colour:red'" in _err(capsys)


def test_missing_checkpoint_says_so_and_exits_2(grid_cfg, tmp_path, capsys):
    ck = tmp_path / "none.pt"
    assert main(["run", str(grid_cfg), "--policy", "tsdit", "--checkpoint", str(ck), "--out", str(tmp_path)]) == 2
    assert "none.pt: no checkpoint available" in _err(capsys)


def test_malformed_and_unknown_run_yaml_exit_2(grid_cfg, tmp_path, capsys):
    bad = tmp_path / "run.yaml"
    bad.write_text("policy: [cv\n")
    assert main(["run", str(grid_cfg), "--config", str(bad)]) == 2
    assert "run.yaml: malformed YAML" in _err(capsys)
    bad.write_text("policy: cv\nspeed_up: 3\n")
    assert main(["run", str(grid_cfg), "--config", str(bad)]) == 2
    assert "run.yaml: unknown key 'speed_up'" in _err(capsys)
    bad.write_text("policy: cv\nsteps: many\n")
    assert main(["run", str(grid_cfg), "--config", str(bad)]) == 2
    assert "run.yaml: 'steps' must be int" in _err(capsys)


def test_yaml_config_keys_mirror_flags_and_flags_win(grid_cfg, tmp_path):
    y = tmp_path / "run.yaml"
    y.write_text(f"policy: cv\nsteps: 50\nout: {tmp_path / 'from_yaml'}\nlearned: ratio:0.5\n")
    assert main(["run", str(grid_cfg), "--config", str(y), "--steps", "30"]) == 0
    s = json.loads((tmp_path / "from_yaml" / "summary.json").read_text())
    assert s["steps"] == 30 and s["policy"] == "cv" and s["learned"] == "ratio:0.5"


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupted_run_leaves_valid_outputs(grid_cfg, tmp_path, sig, code):
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "run", str(grid_cfg), "--policy", "cv", "--steps", "100000",
         "--out", str(out)],
        stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    deadline = time.time() + 60
    while not (out / "fcd.xml").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.5)
    proc.send_signal(sig)
    proc.wait(timeout=60)
    assert proc.returncode == code
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and 0 < s["steps"] < 100000
    for name in ("fcd.xml", "tripinfo.xml", "collisions.xml"):
        ET.parse(out / name)  # well-formed: SUMO closed its outputs


def test_sampling_steps_beyond_the_checkpoints_schedule_exit_2(grid_cfg, tmp_path, capsys):
    assert main(["run", str(grid_cfg), "--sampling-steps", "5000", "--steps", "5", "--out", str(tmp_path)]) == 2
    assert "--sampling-steps: sampling steps 5000 outside 1..100" in _err(capsys)
    assert main(["run", str(grid_cfg), "--sampling-steps", "0", "--out", str(tmp_path)]) == 2
    assert "sampling_steps must be at least 1, got 0" in _err(capsys)


def test_a_tracking_horizon_beyond_the_plan_exits_2_naming_it(grid_cfg, tmp_path, capsys):
    assert main(["run", str(grid_cfg), "--track-s", "9", "--steps", "5", "--out", str(tmp_path)]) == 2
    assert "track_s must be within 0..8 (the plan's horizon), got 9.0" in _err(capsys)


def test_a_number_of_candidates_outside_1_to_16_exits_2_naming_it(grid_cfg, tmp_path, capsys):
    assert main(["run", str(grid_cfg), "--candidates", "0", "--steps", "5", "--out", str(tmp_path)]) == 2
    assert "candidates must be within 1..16, got 0" in _err(capsys)


def test_a_start_noise_scale_outside_0_to_1_exits_2_naming_it(grid_cfg, tmp_path, capsys):
    assert main(["run", str(grid_cfg), "--noise-scale", "1.5", "--steps", "5", "--out", str(tmp_path)]) == 2
    assert "noise_scale must be within 0..1, got 1.5" in _err(capsys)
    assert main(["evaluate", "--scenario", str(grid_cfg), "--noise-scale", "-1", "--out", str(tmp_path)]) == 2
    assert "noise_scale must be within 0..1, got -1.0" in _err(capsys)
